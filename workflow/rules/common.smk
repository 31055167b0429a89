# Shared by every rules file -- the validated config, every result path, the input functions and
# get_final_output(). Rule files hold rules only; their logic is one call into earlywarn.
import json
import os
import re
import sys
from pathlib import Path

from earlywarn import stages
from earlywarn.collect.job import BOOKKEEPING, live_config, rollout_code, run_job, shard_config, shard_spec
from earlywarn.analysis.fitting import config_keys as fit_config_keys
from earlywarn.config import (ConfigError, check_layers, imported_study, is_imported, load_config, repo_path,
                              study_config, study_policy, subset, with_k)
from earlywarn.paper import registry as paper_registry
from earlywarn.policies import backend
from earlywarn.provenance import code_files
from earlywarn.registries import names as registry_names
from earlywarn.traces.traceset import manifest_layers


def _die(err):
    # one line naming the key; raised at parse time, before any job runs
    sys.stderr.write(f"{err}\n")
    raise SystemExit(1)


try:
    # config.yaml, then each --configfile, then --config (collections/protocols replaced wholesale)
    NAMES = registry_names()          # the schema's shift, monitor, response and backend names
    EW = load_config(study_config(Path(workflow.basedir) / "config.yaml", workflow.overwrite_configfiles,
                                  workflow.config_settings.config), names=NAMES)
    BACKEND = backend(EW["policy"]["backend"])
    BACKEND.check(EW)
except ConfigError as err:
    _die(err)

POLICY = study_policy(EW)       # policy.backend, or the imported collections' source.policy
K = EW["labels"]["horizon_k"]
PKG_DIR = Path(workflow.basedir) / "src" / "earlywarn"

# ---- paths ---------------------------------------------------------------------------------
RESULTS = "results"
ROLLOUTS = f"{RESULTS}/rollouts"
ROLLOUT_PARTIAL = f"{ROLLOUTS}/.partial"   # finished episodes of unfinished shards (resume)
SHARD = f"{ROLLOUTS}/{POLICY}/{{shift}}/task{{task}}/seed{{seed}}"
# an imported collection's one shard (collections.<name>.source; rule import_source)
IMPORTED = f"{RESULTS}/imported/{POLICY}/{{collection}}"
# an online-response shard: the controller ran live with monitor {kind} at {layer} (responses.*)
LIVE_SHARD = f"{ROLLOUTS}/{POLICY}/{{shift}}/task{{task}}/seed{{seed}}_{{response}}_{{kind}}_L{{layer}}"
OFFLINE = {
    stage: f"{RESULTS}/{stage}/{POLICY}/K{{k}}"
    for stage in ("labels", "splits", "monitors", "scores", "metrics", "bootstrap", "warnings", "online", "conformal")
}
EVENTS = f"{RESULTS}/events/{POLICY}/{{collection}}.parquet"
LABELS = f"{OFFLINE['labels']}/{{collection}}.parquet"
SPLIT = f"{OFFLINE['splits']}/{{protocol}}.json"
MONITORS = f"{OFFLINE['monitors']}/{{protocol}}.npz"
SCORES = f"{OFFLINE['scores']}/{{protocol}}.parquet"
METRICS = f"{OFFLINE['metrics']}/{{protocol}}.parquet"
BOOTSTRAP = f"{OFFLINE['bootstrap']}/{{protocol}}.parquet"
PAIRED = f"{OFFLINE['bootstrap']}/{{protocol}}_paired.parquet"
REFIT = f"{OFFLINE['bootstrap']}/{{protocol}}_refit.parquet"
ADDED = f"{RESULTS}/added/{POLICY}/K{{k}}/{{protocol}}.parquet"
ADDED_PAIRED = f"{RESULTS}/added/{POLICY}/K{{k}}/{{protocol}}_paired.parquet"
STRENGTH = f"{RESULTS}/strength/{POLICY}/K{{k}}/{{protocol}}.parquet"
WARNINGS = f"{OFFLINE['warnings']}/{{protocol}}.parquet"
ONLINE = f"{OFFLINE['online']}/{{protocol}}.parquet"
CONFORMAL = f"{OFFLINE['conformal']}/{{protocol}}.parquet"
CONFORMAL_TRACES = f"{OFFLINE['conformal']}/{{protocol}}_traces.parquet"
AUDIT = f"{RESULTS}/audit/{POLICY}/{{collection}}"
AUDIT_FILE = [str(repo_path(EW["labels"]["audit_file"]))] if EW["labels"]["audit_file"] else []
POLICY_DIR = f"{RESULTS}/policy/minivla"
DEMOS = f"{POLICY_DIR}/demos/task{{task}}_part{{part}}.npz"
DEMO_FILES = expand(DEMOS, task=EW["env"]["tasks"], part=range(EW["demos"]["shards"]))   # what BC and DAgger read
POLICY_STAGES = f"{POLICY_DIR}/stages"
DAGGER = f"{POLICY_STAGES}/dagger{{round}}_task{{task}}.npz"


def policy_stage(rounds):
    """The training checkpoint after ``rounds`` DAgger rounds (0: behaviour cloning)."""
    return f"{POLICY_STAGES}/bc.pt" if int(rounds) == 0 else f"{POLICY_STAGES}/round{int(rounds)}.pt"


PAPER = "paper_outputs"
LOGS = "logs"
OFFLINE_LOGS = f"{LOGS}/offline/{POLICY}/K{{k}}"
PAPER_LOGS = f"{LOGS}/paper/{POLICY}"
# one Snakemake benchmark TSV per job, logs/benchmark/<rule>/<job>.tsv (wall s, CPU s, max RSS);
# `earlywarn runtimes` turns them into the wall time per stage and the cost per rollout step
BENCHMARKS = f"{LOGS}/benchmark"
STAGE_PATHS = {"events": EVENTS, "labels": LABELS, "splits": SPLIT, "scores": SCORES, "metrics": METRICS, "warnings": WARNINGS, "monitors": MONITORS,
               "bootstrap": BOOTSTRAP, "paired": PAIRED, "refit": REFIT, "added": ADDED, "added_paired": ADDED_PAIRED, "strength": STRENGTH, "online": ONLINE, "conformal": CONFORMAL,
               "conformal_traces": CONFORMAL_TRACES}


def package_files(files):
    """Package-relative source files as rule inputs, relative to the working directory (a
    change to any of them reruns the rule)."""
    return [os.path.relpath(PKG_DIR / f) for f in files]


def code(*entries, skip=()):
    """The package source files ``entries`` import (earlywarn.provenance.code_files)."""
    return package_files(code_files(*entries, skip=skip, pkg_dir=PKG_DIR))


#: the code a shard's bytes depend on (also its partial episodes' fingerprint)
ROLLOUT_CODE = package_files(rollout_code(EW, pkg_dir=PKG_DIR))


def stage_code(name):
    """Code inputs of the offline stage adapter ``earlywarn.stages.<name>``."""
    return code(f"earlywarn.stages:{name}")


# config keys of the detectors (the events, audit and online stages)
DETECTOR_KEYS = ["labels.tau", "labels.detectors"]
# config keys that reach the fit and warnings stages (the monitors' own parameters included)
FIT_KEYS = fit_config_keys()
WARNING_KEYS = [f"warnings.{k}" for k in ("percentile", "consecutive", "active_steps", "cooldown", "window_factor")]
# config keys that reach the conformal stage (the figure-only conformal.monitor/figure_alpha do not)
CONFORMAL_KEYS = ["labels.horizon_k", "fit.shift"] + WARNING_KEYS + [
    f"conformal.{k}" for k in ("alphas", "fit_fraction", "seed", "smooth", "min_episodes", "sigma_floor", "examples")]


# ---- shards and collections ----------------------------------------------------------------
def shard(shift, task, seed):
    return SHARD.format(shift=shift, task=task, seed=seed)


def collection_shards(name, shifts=None):
    """Shard directories of a collection (optionally only some shifts); an imported collection
    has one shard, of shift clean."""
    col = EW["collections"][name]
    if is_imported(col):
        return [IMPORTED.format(collection=name)] if shifts is None or "clean" in shifts else []
    return [shard(s, t, col["seed"]) for s in col["shifts"] if shifts is None or s in shifts
            for t in EW["env"]["tasks"]]


def _source_files():
    """{collection: the files its source is read from} (the import rule's inputs); a source
    that cannot be listed is a one-line error at parse time."""
    from earlywarn.sources import SourceError
    from earlywarn.sources.importer import source_files

    out = {}
    for name, col in EW["collections"].items():
        if is_imported(col):
            src = col["source"]
            try:
                out[name] = [str(p) for p in source_files(src["format"], repo_path(src["path"]))]
            except SourceError as err:
                _die(f"config: collections.{name}.source: {str(err).removeprefix('source: ')}")
    return out


SOURCE_FILES = _source_files()


def all_shards():
    return list(dict.fromkeys(p for name in EW["collections"] for p in collection_shards(name)))


# collections each protocol reads, in role order (fit, calibrate, evaluate), without repeats
PROTO_COLS = {p: list(dict.fromkeys(spec[r] for r in ("fit", "calibrate", "evaluate")))
              for p, spec in EW["protocols"].items()}


def role(protocol, r):
    return EW["protocols"][protocol][r]


def fit_shifts():
    """Shifts of the fitting collection the fit stage reads: the fit shift, and clean (its
    successes join the fit when fit.clean_successes; the shift-offset diagnostic always)."""
    return [EW["fit"]["shift"], "clean"]


def rollout_spec(wc, output):
    """The job spec of shard (shift, task, seed); a shard the config does not define is a
    one-line ConfigError naming the key."""
    return shard_spec(EW, wc.shift, wc.task, wc.seed, output[0], ROLLOUT_PARTIAL)


def rollout_runtime(wc):
    """Minutes a rollout job may take: its episodes at up to max_steps steps of about 0.25 s on
    one CPU core, plus setup."""
    n_eps = len(json.loads(rollout_spec(wc, ["-"]))["resets"])
    return int(10 + n_eps * EW["env"]["max_steps"] * 0.25 / 60)


# ---- input functions -------------------------------------------------------------------------
def labels_of(protocol, k, roles=("fit", "calibrate", "evaluate")):
    cols = dict.fromkeys(role(protocol, r) for r in roles)
    return [LABELS.format(collection=c, k=k) for c in cols]


def score_shards(wc):
    return list(dict.fromkeys(collection_shards(role(wc.protocol, "calibrate"), ["clean"])
                              + collection_shards(role(wc.protocol, "evaluate"))))


def live_shards():
    """{response: [shard dirs]} of the online-response collections (responses.collections)."""
    r, out = EW["responses"], {}
    for resp, col in r["collections"].items():
        out[resp] = [LIVE_SHARD.format(shift=s, task=t, seed=col["seed"], response=resp, kind=kind, layer=layer)
                     for s in col["shifts"] for t in EW["env"]["tasks"] for kind in r["monitors"]
                     for layer in r["layers"]]
    return out


def online_shard_map(protocol):
    """{response: [shard dirs]} the online stage of ``protocol`` summarises: warnings.online_shards
    and, for responses.protocol, the online-response collections' shards."""
    out = {k: list(v) for k, v in EW["warnings"]["online_shards"].items()}
    if protocol == EW["responses"]["protocol"]:
        for resp, paths in live_shards().items():
            out[resp] = list(dict.fromkeys(out.get(resp, []) + paths))
    return out


def online_shards(wc):
    return sorted({p for ps in online_shard_map(wc.protocol).values() for p in ps})


def live_inputs(wc):
    """The fit stage's monitors and the warnings stage's threshold table an online-response shard
    runs with (responses.protocol, main K)."""
    proto = EW["responses"]["protocol"]
    return {"monitors": MONITORS.format(protocol=proto, k=K), "warnings": WARNINGS.format(protocol=proto, k=K)}


def live_spec(wc, output):
    """The job spec of an online-response shard (:func:`earlywarn.collect.job.live_config`)."""
    return shard_spec(EW, wc.shift, wc.task, wc.seed, output[0], ROLLOUT_PARTIAL,
                      live={"kind": wc.kind, "layer": wc.layer, "response": wc.response, **live_inputs(wc)})


def paper_inputs(wc):
    """Named inputs of paper output ``wc.file``, from its registry entry, plus its code."""
    out = PAPER_FILES[wc.file]
    named = {}
    for key, inp in out.inputs.items():
        proto = paper_registry.resolve_protocol(inp.protocol, EW)
        if inp.optional and proto not in EW["protocols"]:
            continue                                  # e.g. the layer figure's held-out points
        ks = paper_registry.ks_of(inp, EW)
        if inp.stage in ("labels", "events"):
            cols = list(EW["collections"]) if inp.protocol == "all" else PROTO_COLS[proto]
            path = LABELS if inp.stage == "labels" else EVENTS
            named[key] = list(dict.fromkeys(path.format(collection=c, k=k) for k in ks for c in cols))
        else:
            named[key] = [STAGE_PATHS[inp.stage].format(protocol=proto, k=k) for k in ks]
    named["code"] = stage_code("paper")
    return named


def paper_cfg(file):
    return subset(EW, paper_registry.config_keys(PAPER_FILES[file]))


def caption_text(file):
    """The caption of paper output ``file`` (``workflow/report/<caption file>``)."""
    return (Path(workflow.basedir) / "workflow" / "report" / PAPER_FILES[file].caption_file).read_text()


#: {file name: registry entry} of every paper output this config builds
PAPER_FILES = {f: o for o in paper_registry.outputs(EW).values() for f in o.files()}


def get_final_output():
    """Every paper output the default target builds (one per file of each registry entry), and
    the label-audit page of every collection when the shards store frames."""
    audit = [f"{AUDIT}/index.html".format(collection=c) for c, col in EW["collections"].items()
             if EW["capture"]["frames"] and not is_imported(col)]
    return [f"{PAPER}/{f}" for f in PAPER_FILES] + audit


# ---- parse-time checks -----------------------------------------------------------------------
_held, _source = manifest_layers(all_shards())
if _held is not None:
    try:
        check_layers(EW, _held, _source)
    except ConfigError as err:
        _die(err)

