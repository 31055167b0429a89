# Shared by the rules (workflow/rules/stages.smk makes one per row of earlywarn.pipeline.STAGES):
# the validated config, the result paths (from the stage table), the input kinds a stage's row
# names (INPUTS), the config-key resolvers (KEYS) and get_final_output().
import json
import os
import re
import sys
from pathlib import Path

from earlywarn import pipeline
from earlywarn.collect.job import BOOKKEEPING, live_config, rollout_code, shard_config, shard_spec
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

# ---- paths (every template from the stage table, earlywarn.pipeline) -----------------------------
def P(stage, key=None):
    """The path template of ``stage``'s output ``key`` (its main one by default) for this study's policy."""
    return pipeline.path(stage, key, policy=POLICY)


RESULTS, LOGS, PAPER = pipeline.RESULTS, pipeline.LOGS, pipeline.PAPER
ROLLOUTS = f"{RESULTS}/rollouts"
ROLLOUT_PARTIAL = f"{ROLLOUTS}/.partial"   # finished episodes of unfinished shards (resume)
SHARD = P("rollout")
# an online-response shard: the controller ran live with monitor {kind} at {layer} (responses.*)
LIVE_SHARD = P("rollout_live")
# an imported collection's one shard (collections.<name>.source; rule import_source)
IMPORTED = P("import_source")
EVENTS = P("events")
LABELS = P("label")
SPLIT = P("split")
MONITORS = P("fit")
SCORES = P("score")
METRICS = P("metrics")
BOOTSTRAP = P("bootstrap")
PAIRED = P("bootstrap", "paired")
REFIT = P("refit")
ADDED = P("added_value")
ADDED_PAIRED = P("added_value", "paired")
STRENGTH = P("strength")
WARNINGS = P("warnings")
ONLINE = P("online")
CONFORMAL = P("conformal")
CONFORMAL_TRACES = P("conformal", "traces")
AUDIT = str(Path(P("audit")).parent)
AUDIT_FILE = [str(repo_path(EW["labels"]["audit_file"]))] if EW["labels"]["audit_file"] else []
POLICY_DIR = pipeline.POLICY_DIR
DEMOS = P("demos")
DEMO_FILES = expand(DEMOS, task=EW["env"]["tasks"], part=range(EW["demos"]["shards"]))   # what BC and DAgger read
POLICY_STAGES = pipeline.POLICY_STAGES
DAGGER = P("dagger_rollouts")


def policy_stage(rounds):
    """The training checkpoint after ``rounds`` DAgger rounds (0: behaviour cloning)."""
    return P("train_bc", "ckpt") if int(rounds) == 0 else P("train_dagger", "ckpt").format(next=int(rounds))


# the paper registry's names of the intermediate tables a paper output reads
STAGE_PATHS = {"events": EVENTS, "labels": LABELS, "splits": SPLIT, "scores": SCORES, "metrics": METRICS,
               "warnings": WARNINGS, "monitors": MONITORS, "bootstrap": BOOTSTRAP, "paired": PAIRED, "refit": REFIT,
               "added": ADDED, "added_paired": ADDED_PAIRED, "strength": STRENGTH, "online": ONLINE,
               "conformal": CONFORMAL, "conformal_traces": CONFORMAL_TRACES}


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
DETECTOR_KEYS = list(pipeline.DETECTOR_KEYS)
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


# ---- what a stage's row names: its input kinds, its config keys, its resources -----------------
def _fit_and_evaluate_shards(wc):
    """The fitting collection's shards of the fit shifts and the evaluation collection's fit-shift
    shards (the refit and added-value stages)."""
    return list(dict.fromkeys(collection_shards(role(wc.protocol, "fit"), fit_shifts())
                              + collection_shards(role(wc.protocol, "evaluate"), [EW["fit"]["shift"]])))


def _shifts(which):
    return {"fit": fit_shifts(), "clean": ["clean"], "fit_shift": [EW["fit"]["shift"]], None: None}[which]


#: {kind: fn(stage, wildcards, *args)} -- what an input of a stage's row (earlywarn.pipeline.In) resolves to
INPUTS = {
    "out": lambda st, wc, stage, key=None: pipeline.path(stage, key, policy=POLICY, **dict(wc.items())),
    "code": lambda st, wc, *entries: code(*entries, skip=BOOKKEEPING),
    "rollout_code": lambda st, wc: ROLLOUT_CODE,
    "policy_weights": lambda st, wc: BACKEND.weights(EW),
    "source_files": lambda st, wc: SOURCE_FILES[wc.collection],
    "collection_shards": lambda st, wc: collection_shards(wc.collection),
    "audit_file": lambda st, wc: AUDIT_FILE,
    "labels": lambda st, wc, *roles: labels_of(wc.protocol, wc.k, roles or ("fit", "calibrate", "evaluate")),
    "role_shards": lambda st, wc, r, shifts=None: collection_shards(role(wc.protocol, r), _shifts(shifts)),
    "score_shards": lambda st, wc: score_shards(wc),
    "refit_shards": lambda st, wc: _fit_and_evaluate_shards(wc),
    "added_shards": lambda st, wc: _fit_and_evaluate_shards(wc),
    "sweep_shards": lambda st, wc: [p for c in EW["strength_sweep"]["collections"]
                                    for p in collection_shards(c, [EW["strength_sweep"]["shift"]])],
    "online_shards": lambda st, wc: online_shards(wc),
    "live_monitors": lambda st, wc: live_inputs(wc)["monitors"],
    "live_warnings": lambda st, wc: live_inputs(wc)["warnings"],
    "paper_inputs": lambda st, wc: paper_inputs(wc),
    "demo_files": lambda st, wc: DEMO_FILES,
    "dagger_files": lambda st, wc: expand(DAGGER, round=range(int(wc.next)), task=EW["env"]["tasks"]),
    "policy_stage": lambda st, wc, which: policy_stage(int(wc.round) if which == "round" else int(wc.next) - 1),
    "last_policy_stage": lambda st, wc, what="ckpt": (policy_stage(EW["train"]["dagger"]["rounds"])
                                                     .replace(".pt", ".prov.json" if what == "prov" else ".pt")),
}


def stage_inputs(st, wc):
    """The named inputs of a job of stage ``st`` (a row of the stage table) and its code (the
    package files its adapter imports, unless the row names its code)."""
    named = {}
    for key, spec in st.inputs.items():
        got = INPUTS[spec.kind](st, wc, *spec.args)
        if spec.kind == "paper_inputs":
            named.update(got)
        else:
            named[key] = got
    if "code" not in named and st.command == "stage":
        named["code"] = stage_code(st.name)
    return named


#: {resolver: fn(wildcards, input) -> the config values that reach the job}, for rows whose keys name one
# functions of the wildcards only: Snakemake's params trigger skips params derived from input or output
KEYS = {
    "rollout": lambda wc: shard_config(EW, wc.shift, int(wc.seed)),
    "rollout_live": lambda wc: live_config(EW, wc.shift, int(wc.seed), wc.kind, wc.layer, **live_inputs(wc),
                                           response=wc.response),
    "import_source": lambda wc: subset(EW, [f"collections.{wc.collection}.source"]),
    "split": lambda wc: subset(EW, [f"protocols.{wc.protocol}", "fit.shift", "fit.clean_successes"]
                                      + [f"collections.{c}" for c in PROTO_COLS[wc.protocol]]),
    "fit": lambda wc: subset(EW, FIT_KEYS),
    "refit": lambda wc: subset(EW, FIT_KEYS + ["bootstrap"]),
    "added_value": lambda wc: subset(EW, FIT_KEYS + ["added_value", "bootstrap", "fit.max_iter", "env.max_steps"]),
    "warnings": lambda wc: subset(EW, ["labels.horizon_k"] + WARNING_KEYS),
    "conformal": lambda wc: subset(EW, CONFORMAL_KEYS),
    "online": lambda wc: {**subset(EW, ["labels.horizon_k", "labels.band_factor", "warnings.window_factor"]
                                          + DETECTOR_KEYS), "online_shards": online_shard_map(wc.protocol)},
    "paper": lambda wc: paper_cfg(wc.file),
}


def stage_cfg(st, wc):
    """The config values that reach a job of ``st`` (``params.cfg``; K from the ``{k}`` wildcard)."""
    cfg = KEYS[st.keys](wc) if isinstance(st.keys, str) else subset(EW, list(st.keys))
    return with_k(cfg, wc.k) if "k" in st.wildcards() else cfg


def stage_params(st):
    """The rule's params: ``cfg`` (what reaches it: a change reruns the job), the paper outputs'
    name and caption (the report reads them), and ``job``: the JSON the job's command runs
    (``python -m earlywarn.run``)."""
    params = {"cfg": lambda wc, st=st: stage_cfg(st, wc)}
    if st.name == "paper":
        params["name"] = lambda wc: PAPER_FILES[wc.file].name
        params["caption"] = lambda wc: caption_text(wc.file)
    params["job"] = lambda wc, input, output, st=st: stage_job(st, wc, input, output)
    # the interpreter Snakemake runs in (its venv); a function of input, so Snakemake's params
    # trigger leaves it out and another checkout or venv path reruns nothing
    params["python"] = lambda wc, input: PYTHON
    return params


def stage_job(st, wc, input, output):
    named = lambda nl: {k: (list(v) if not isinstance(v, str) else v) for k, v in nl.items()}
    params = {"cfg": stage_cfg(st, wc)}
    if st.name == "paper":
        params["name"] = PAPER_FILES[wc.file].name
    if st.command == "rollout":
        live = ({"kind": wc.kind, "layer": wc.layer, "response": wc.response, **live_inputs(wc)}
                if st.name == "rollout_live" else None)
        params["spec"] = shard_spec(EW, wc.shift, wc.task, wc.seed, output[0], ROLLOUT_PARTIAL, live=live)
    return json.dumps({"stage": st.name, "input": named(input), "output": named(output), "params": params,
                       "wildcards": dict(wc.items()), "log": st.log.format(policy=POLICY, **dict(wc.items()))},
                      default=str)   # keys in config order: a table's rows follow it (collections)


def stage_outputs(st):
    """The rule's named outputs: the row's, directories marked, every file output's sidecar, and
    the paper output into the report."""
    out = {}
    for key in st.outputs:
        p = P(st.name, key)
        if key in st.directories:
            out[key] = directory(p)
        elif st.report:
            out[key] = report(p, caption="../report/paper_output.rst", category=st.report, labels={"output": "{file}"})
        else:
            out[key] = p
    out.update({k: v.format_map(pipeline._Keep(policy=POLICY)) for k, v in st.sidecars().items()})
    return out


def stage_resources(st):
    """``mem_mb`` and ``runtime`` (minutes) of the row (the rollout ones from the policy backend and
    the shard's episodes), and the rollout's ``gpu``."""
    res = BACKEND.resources(EW)
    out = {"mem_mb": res["mem_mb"] if st.mem_mb == "rollout_mem" else st.mem_mb,
           "runtime": rollout_runtime if st.runtime == "rollout_runtime" else st.runtime}
    if st.command == "rollout":
        out["gpu"] = res["gpu"]
    return out


def stage_threads(st):
    if isinstance(st.threads, int):
        return st.threads
    section, key = st.threads.split(".")
    return EW[section][key]


#: the command every job runs (the JSON is the rule's params.job): a stage's stderr is its log
PYTHON = sys.executable
COMMANDS = {"stage": "{params.python:q} -m earlywarn.run {params.job:q} 2> {log:q}",
            "rollout": "{params.python:q} -m earlywarn.run {params.job:q}"}


# ---- parse-time checks -----------------------------------------------------------------------
_held, _source = manifest_layers(all_shards())
if _held is not None:
    try:
        check_layers(EW, _held, _source)
    except ConfigError as err:
        _die(err)

