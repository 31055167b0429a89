"""One adapter per stage (a row of :data:`earlywarn.pipeline.STAGES`): read the inputs, make one
library call, write the outputs and their provenance sidecars. A stage's job runs one of these
in a process of its own (``python -m earlywarn.run``, :mod:`earlywarn.run`)::

    stages.fit(input, output, params, log)

Every output ``X`` gets ``X.prov.json`` beside it (git state, the config values that reached it
and their hash, sha256 of every input, versions, rule, command, and the trace shards the numbers
came from). The log file is opened first, so a failing stage leaves its traceback there. Heavy
imports happen inside the functions, so importing this module at parse time costs nothing.
"""
from __future__ import annotations

import contextlib
import json
import logging
import sys
import time
from pathlib import Path
from typing import Iterable, Mapping

log = logging.getLogger("earlywarn.stages")


# ---------------------------------------------------------------------------------------------
# plumbing
# ---------------------------------------------------------------------------------------------
class Named(list):
    """A list with attributes, as Snakemake hands ``input``/``output``/``params`` to ``run:``:
    lets the stage functions be called outside Snakemake (benchmarks, tests, notebooks)."""

    def __init__(self, items=(), **named):
        flat = list(items)
        for v in named.values():
            flat += v if isinstance(v, list) else [v]
        super().__init__(flat)
        self._names = list(named)
        for k, v in named.items():
            setattr(self, k, v)

    def get(self, k, default=None):
        return getattr(self, k, default)

    def items(self):
        return [(k, getattr(self, k)) for k in self._names]


@contextlib.contextmanager
def logging_to(path=None):
    """Send the ``earlywarn`` logger to the stage's log from the start. In a job (``path`` None:
    ``python -m earlywarn.run``) that is the process's stderr, which the rule's command redirects
    into the rule's log file (the progress bars go there too); called outside a job (a benchmark,
    a test, a notebook) with a ``path``, that file, opened here. A failure's traceback is logged."""
    fh = None
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(path, "w")
    handler = logging.StreamHandler(fh if fh is not None else sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("earlywarn")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    t0 = time.time()
    try:
        yield
        log.info("done in %.2f s", time.time() - t0)
    except BaseException:
        log.exception("failed after %.2f s", time.time() - t0)
        raise
    finally:
        root.removeHandler(handler)
        if fh is not None:
            fh.close()


def prov_path(output: str | Path) -> Path:
    """Where the provenance record of ``output`` lives: ``<output>.prov.json``."""
    return Path(str(output) + ".prov.json")


def _files(inputs: Iterable[str]) -> list[str]:
    """Input paths to checksum: a shard directory counts through its ``manifest.json`` (which
    holds the sha256 of every file in it)."""
    out = []
    for p in inputs:
        p = Path(p)
        if p.is_dir():
            out.append(str(p / "manifest.json"))
        elif p.is_file():
            out.append(str(p))
    return sorted(dict.fromkeys(out))


def _prov(output_path, input, params, rule: str, extra: Mapping | None = None) -> None:
    """Write the provenance record of ``output_path`` (one path or a list; the record goes next
    to the first). ``config`` holds the config values that reached the output: this rule's
    ``params.cfg`` merged over those recorded by every input's own sidecar (so a table's record
    also names e.g. ``labels.negative_cap``, which reached it through the monitors)."""
    from earlywarn.config import config_hash, deep_merge
    from earlywarn.provenance import collect, write_json
    from earlywarn.traces.shard import sha256_file

    outs = [output_path] if isinstance(output_path, (str, Path)) else list(output_path)
    outs = [o for o in outs if not str(o).endswith(".prov.json")]
    own = dict(params.get("cfg", {})) if hasattr(params, "get") else {}
    upstream: dict = {}
    shards = set()
    for p in (str(x) for x in input):
        pp = Path(p)
        if pp.is_dir() and (pp / "manifest.json").is_file():
            shards.add(str(pp))
        side = prov_path(p)
        if side.is_file():
            with open(side) as fh:
                up = json.load(fh)
            shards.update(up.get("shards", []))
            upstream = deep_merge(upstream, up.get("config", {}))
    cfg = deep_merge(upstream, own)
    rec = collect(config_subset=cfg, inputs=_files(str(x) for x in input), rule=rule,
                  command=" ".join(sys.argv), extra=dict(extra or {}))
    rec["config_own"] = own
    rec["config_own_hash"] = config_hash(own)
    rec["rebuild"] = f"snakemake {outs[0]}"
    rec["outputs"] = {str(o): sha256_file(o) for o in outs if Path(o).is_file()}
    rec.setdefault("shards", sorted(shards))
    rec["workdir"] = str(Path.cwd())   # recorded paths are relative to this directory
    write_json(prov_path(outs[0]), rec)


def _cfg(params) -> dict:
    return dict(params.cfg)


def _traces(paths):
    from earlywarn.traces.traceset import TraceSet

    return TraceSet(list(paths))


def _verify_layers(ts, layers) -> None:
    """Check the sha256 of every shard's activation file of ``layers`` against its manifest
    (a ``TraceError`` naming the file otherwise) before a stage reads them."""
    t0 = time.perf_counter()
    for layer in layers:
        ts.verify_layer(layer)
    log.info("verified the activation checksums of %d layer(s) in %d shard(s) in %.1f s",
             len(layers), len(ts.paths), time.perf_counter() - t0)


def kept(scores):
    """The score rows before the failure (``keep``): what the warning replay and the conformal
    band read (a score table also holds the steps from τ on, for the time-matched metrics)."""
    return scores[scores["keep"].astype(bool)]


def _write_parquet(frame, path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    frame.to_parquet(path, index=False)


# ---------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------
#: columns of the events table (one row per episode; the events stage)
EVENTS_COLUMNS = ["episode_id", "collection", "shard_path", "policy", "shift", "strength", "task_id", "seed", "reset_id",
                  "success", "n_steps", "aborted", "failure_kind", "failure_t", "tau_onset", "tau_confirm",
                  "tau_detected", "n_pauses", "n_recovered_drops", "n_recovered_wrong", "audit", "audit_tau",
                  "timing_error", "excluded", "events"]


def detector_settings(cfg: Mapping):
    """(DetectorParams, labels.tau) of a config's ``labels`` section."""
    from earlywarn.analysis.detectors import DetectorParams

    lab = cfg["labels"]
    return DetectorParams.from_config(lab.get("detectors")), lab.get("tau", "onset")


def import_source(input, output, params, log_files):
    """A collection's source (``collections.<name>.source``) → its imported shard, every episode
    checked before anything is written (:func:`earlywarn.sources.importer.import_source`)."""
    with logging_to(log_files[0]):
        from earlywarn.config import repo_path
        from earlywarn.provenance import collect
        from earlywarn.sources.importer import import_source as run

        src = _cfg(params)["collections"][params.collection]["source"]
        rec = collect(config_subset=_cfg(params), rule="import_source", command=" ".join(sys.argv))
        summary = run(src["format"], repo_path(src["path"]), output.shard, src["policy"], params.collection,
                      manifest_extra={k: rec[k] for k in ("git", "config", "config_hash", "versions", "created")
                                      if k in rec})
        log.info("imported %s (%s) as %s: %s", src["path"], src["format"], output.shard, summary)


def source_files(shards) -> dict:
    """{source file: sha256} that the imported shards among ``shards`` were read from (their
    manifests' ``source.files``; empty for rollout shards)."""
    out = {}
    for sh in shards:
        m = Path(sh) / "manifest.json"
        if m.is_file():
            out.update(json.loads(m.read_text()).get("source", {}).get("files", {}))
    return dict(sorted(out.items()))


def _imported(ts) -> bool:
    """Whether the shards of a trace set are imported ones (then all are: one collection)."""
    return any(m.get("trace_kind") == "imported" for m in ts.manifests)


def events(input, output, params, log_files):
    """Shards of one collection (+ the optional ``labels.audit_file``) → the events table: every
    episode's detector events, its failure (kind, onset, confirmation) and τ (``labels.tau``),
    the audit's verdicts applied (:mod:`earlywarn.analysis.detectors`, :mod:`earlywarn.analysis.audit`)."""
    with logging_to(log_files[0]):
        import numpy as np

        from earlywarn.analysis.audit import apply_audit, read_audit_file
        from earlywarn.analysis.detectors import failure_times, given_failure_times

        det, tau = detector_settings(_cfg(params))
        ts = _traces(input.shards)
        # an imported shard has no world state: its failure times are the source's (or none)
        eps = given_failure_times(ts) if _imported(ts) else failure_times(ts, det, tau)
        audit_path = (input.get("audit") or [None])[0]
        eps, audit = apply_audit(eps, read_audit_file(audit_path) if audit_path else None, audit_path or "", tau)
        eps["collection"] = params.collection
        if "aborted" not in eps.columns:
            eps["aborted"] = False
        eps["aborted"] = eps["aborted"].fillna(False).astype(bool)
        out = eps[EVENTS_COLUMNS].reset_index(drop=True)
        _write_parquet(out, output.events)
        failed = out[~out["success"].astype(bool)]
        log.info("%d episodes, %d failed: %s; tau %s; audit verdicts applied: %s", len(out), len(failed),
                 failed["failure_kind"].value_counts().to_dict(), tau, audit)
        _prov(output.events, input, params, "events", {"shards": sorted(str(p) for p in ts.paths),
                                                       "detectors": det.to_dict(), "tau": tau,
                                                       "audit": {"file": audit_path, **audit},
                                                       "failed": int(len(failed)),
                                                       "median_tau": float(np.nanmedian(failed["failure_t"].astype(float)))
                                                       if len(failed) else None})


def label(input, output, params, log_files):
    """The events table + the shards of one collection → label table (one row per step, see
    :mod:`earlywarn.analysis.labels`)."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.labels import label_steps

        c = _cfg(params)["labels"]
        ts = _traces(input.shards)
        eps = pd.read_parquet(input.events)
        eps = eps[~eps["excluded"].astype(bool)]          # audited not_failure: out of the study
        steps = ts.steps[ts.steps["episode_id"].isin(set(eps["episode_id"]))].copy()
        steps["shard"] = [str(ts.paths[i]) for i in steps["shard"]]
        # a source without failure times: every step of a failed episode is labelled by its outcome
        outcome_only = _imported(ts) and not any(m.get("failure_times") for m in ts.manifests)
        lab = label_steps(eps, steps, c["horizon_k"], c["band_factor"], c["post_failure"], c.get("tau", "onset"),
                          outcome_only=outcome_only)
        lab["audit"] = eps.set_index("episode_id").loc[lab["episode_id"], "audit"].to_numpy()
        lab["collection"] = params.collection
        _write_parquet(lab, output.labels)
        log.info("%d steps, roles %s", len(lab), lab["role"].value_counts().to_dict())
        _prov(output.labels, input, params, "label", {"shards": sorted(str(p) for p in ts.paths),
                                                      "layers": ts.layers, "d": ts.d, "site": ts.site})


def audit(input, output, params, log_files):
    """Shards of one collection + its events table → one audit sheet per episode + index page."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.audit import audit_collection

        det, _ = detector_settings(_cfg(params))
        summary = audit_collection(_traces(input.shards), pd.read_parquet(input.events), params.collection, det,
                                   output.index, output.sheets)
        log.info("audit %s: %s", params.collection, summary)
        _prov(output.index, input, params, "audit", {"audit": summary})


def split(input, output, params, log_files):
    """Label tables → split JSON of one protocol (folds × fit/calibrate/evaluate episode ids)."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.splits import make_protocol_split, save_split

        cfg = _cfg(params)
        spec = cfg["protocols"][params.protocol]
        collections = list(dict.fromkeys(spec[r] for r in ("fit", "calibrate", "evaluate")))   # the labels' order
        labs = pd.concat([pd.read_parquet(p).assign(collection=c)
                          for c, p in zip(collections, input.labels)], ignore_index=True)
        eps = labs.drop_duplicates("episode_id").merge(labs.groupby("episode_id").size().rename("n_steps"),
                                                       left_on="episode_id", right_index=True)
        sp = make_protocol_split(params.protocol, cfg, eps, collections)
        for f in sp["folds"]:
            log.info("fold %s: fit %d, calibrate %d, evaluate %d episodes", f["name"], len(f["fit"]),
                     len(f["calibrate"]), len(f["evaluate"]))
        save_split(output.split, sp)
        _prov(output.split, input, params, "split")


def fit(input, output, params, log_files):
    """Split + labels + fit-collection shards → every registered monitor of every layer (one ``.npz``)."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.fitting import fit_monitors
        from earlywarn.analysis.monitors import save_monitors
        from earlywarn.analysis.splits import load_split
        from earlywarn.config import resolve_layers

        cfg = _cfg(params)
        ts = _traces(input.shards)
        layers = resolve_layers(cfg, ts.layers, "capture")
        _verify_layers(ts, layers)
        mons = fit_monitors(ts, pd.read_parquet(input.labels), load_split(input.split), layers, cfg,
                            params.protocol, progress=True)
        save_monitors(output.monitors, mons)
        _prov(output.monitors, input, params, "fit", {"layers": layers})


def score(input, output, params, log_files):
    """Monitors + split + labels + calibrate/evaluate shards → per-step score table."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.evaluate import score_split
        from earlywarn.analysis.monitors import load_monitors
        from earlywarn.analysis.splits import load_split

        mons = load_monitors(input.monitors)
        K = int(_cfg(params)["labels"]["horizon_k"])
        other = sorted({int(m.meta.K) for m in mons} - {K})
        if other:       # one K everywhere: monitors fitted at another horizon are refused
            raise ValueError(f"score: {input.monitors} holds monitors fitted with K={other[0]}, "
                             f"evaluation uses K={K}")
        lab = pd.concat([pd.read_parquet(p) for p in input.labels], ignore_index=True)
        lab = lab.drop_duplicates(["episode_id", "t"])
        ts = _traces(input.shards)
        layers = sorted({int(m.meta.layer) for m in mons if m.source == "layer"})   # observation monitors: -1
        _verify_layers(ts, layers)
        df = score_split(ts, lab, load_split(input.split), mons, layers, progress=True)
        _write_parquet(df, output.scores)
        log.info("%d scored rows (%d of them after the failure), %d layers, disagreement %s", len(df),
                 int((~df["keep"].astype(bool)).sum()), len(layers),
                 "present" if ts.has_disagreement else "absent")
        _prov(output.scores, input, params, "score", {"layers": layers})


def _aggregate(input) -> str:
    """How the split's folds combine (``aggregate``: ``pool``, or ``mean`` for replicate folds)."""
    from earlywarn.analysis.splits import load_split

    return load_split(input.split).get("aggregate", "pool")


def metrics(input, output, params, log_files):
    """Score table → AUROC/AUPRC/prevalence table."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.evaluate import metrics_table

        _write_parquet(metrics_table(pd.read_parquet(input.scores), params.protocol, _aggregate(input)),
                       output.metrics)
        _prov(output.metrics, input, params, "metrics")


def bootstrap(input, output, params, log_files):
    """Score table → bootstrap intervals (tasks, then episodes within them) + task/seed summaries,
    and the paired differences of the headline monitors against every baseline on the same draws."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.bootstrap import bootstrap_table

        c = _cfg(params)["bootstrap"]
        b, paired = bootstrap_table(pd.read_parquet(input.scores), c["draws"], c["level"], c["seed"], params.protocol,
                                    c["resample"], _aggregate(input))
        _write_parquet(b, output.bootstrap)
        _write_parquet(paired, output.paired)
        log.info("%d interval rows, %d paired differences (%s resampling, %d draws)", len(b), len(paired),
                 c["resample"], c["draws"])
        _prov(output.bootstrap, input, params, "bootstrap")
        _prov(output.paired, input, params, "bootstrap")


def added_value(input, output, params, log_files):
    """Split + labels + fit/evaluate shards → the nested added-value test: Δ of clock + X against
    the clock for every X (:mod:`earlywarn.analysis.added`)."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.added import added_value_table
        from earlywarn.analysis.splits import load_split
        from earlywarn.config import resolve_layers

        cfg = _cfg(params)
        ts = _traces(input.shards)
        layers = resolve_layers(cfg, ts.layers, "capture")
        _verify_layers(ts, layers)
        lab = pd.concat([pd.read_parquet(p) for p in input.labels], ignore_index=True).drop_duplicates(["episode_id", "t"])
        tab, paired, fits = added_value_table(ts, lab, load_split(input.split), layers, cfg, params.protocol)
        _write_parquet(tab, output.added)
        _write_parquet(paired, output.paired)
        log.info("added value: %d interval rows, %d paired differences; fits %s", len(tab), len(paired), fits)
        _prov(output.added, input, params, "added_value", {"fits": fits})
        _prov(output.paired, input, params, "added_value", {"fits": fits})


def refit(input, output, params, log_files):
    """Split + labels + fit/evaluate shards → the held-out headline monitors' intervals with the
    fit set resampled and the monitor refitted in every draw (``bootstrap.refit`` draws)."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.bootstrap import refit_bootstrap
        from earlywarn.analysis.monitors import MONITORS
        from earlywarn.analysis.splits import load_split
        from earlywarn.config import resolve_layers

        cfg = _cfg(params)
        b = cfg["bootstrap"]
        ts = _traces(input.shards)
        layer = max(resolve_layers(cfg, ts.layers, "capture"))
        _verify_layers(ts, [layer])
        lab = pd.concat([pd.read_parquet(p) for p in input.labels], ignore_index=True).drop_duplicates(["episode_id", "t"])
        kinds = [k for k, c in MONITORS.items() if c.warning_table]
        tab = refit_bootstrap(ts, lab, load_split(input.split), layer, cfg, kinds, b["refit"], b["level"], b["seed"],
                              b["resample"])
        _write_parquet(tab, output.refit)
        log.info("refit intervals at layer %d: %s", layer, tab[["monitor", "auroc", "refit_lo", "refit_hi",
                                                               "seconds_per_draw"]].to_dict("records"))
        _prov(output.refit, input, params, "refit", {"layer": layer})


def strength(input, output, params, log_files):
    """Monitors + the strength sweep's shards + the calibration collection's clean shards → per
    strength, the success rate and every monitor's score on successful episodes
    (:mod:`earlywarn.analysis.strength`)."""
    with logging_to(log_files[0]):
        from earlywarn.analysis.monitors import load_monitors
        from earlywarn.analysis.strength import episode_means, strength_table

        c = _cfg(params)
        mons = load_monitors(input.monitors)
        layer = max(int(m.meta.layer) for m in mons if m.source == "layer")
        sweep, ref = _traces(input.sweep), _traces(input.reference)
        _verify_layers(sweep, [layer])
        _verify_layers(ref, [layer])
        b = c["bootstrap"]
        tab = strength_table(episode_means(sweep, mons, layer), episode_means(ref, mons, layer), b["draws"], b["level"],
                             b["seed"])
        _write_parquet(tab, output.strength)
        log.info("strength sweep at layer %d: %s", layer,
                 tab.drop_duplicates("strength")[["strength", "n_episodes", "success_rate"]].to_dict("records"))
        _prov(output.strength, input, params, "strength", {"layer": layer})


def warnings(input, output, params, log_files):
    """Score table → offline replay of the warning controller (every monitor column)."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.evaluate import monitor_columns
        from earlywarn.analysis.warnings import warning_table

        c = _cfg(params)
        sc = kept(pd.read_parquet(input.scores))
        w = c["warnings"]
        tab = warning_table(sc, monitor_columns(sc), c["labels"]["horizon_k"], w["percentile"],
                            w["consecutive"], w["active_steps"], w["cooldown"], w["window_factor"])
        _write_parquet(tab, output.warnings)
        _prov(output.warnings, input, params, "warnings")


def conformal(input, output, params, log_files):
    """Score table → the functional conformal band beside the percentile controller (every
    monitor column, every evaluate shift) and the per-step traces of a few fit-shift evaluate
    episodes (the score-trace figure); see :mod:`earlywarn.analysis.conformal`."""
    with logging_to(log_files[0]):
        import pandas as pd

        from earlywarn.analysis.conformal import conformal_table, example_traces
        from earlywarn.analysis.evaluate import monitor_columns

        c = _cfg(params)
        sc = kept(pd.read_parquet(input.scores))
        cols = monitor_columns(sc)
        w, b = c["warnings"], c["conformal"]
        common = dict(alphas=b["alphas"], percentile=w["percentile"], consecutive=w["consecutive"],
                      active_steps=w["active_steps"], cooldown=w["cooldown"], fit_fraction=b["fit_fraction"],
                      seed=b["seed"], smooth=b["smooth"], min_episodes=b["min_episodes"],
                      sigma_floor=b["sigma_floor"])
        tab = conformal_table(sc, cols, c["labels"]["horizon_k"], window_factor=w["window_factor"], **common)
        tr = example_traces(sc, cols, c["fit"]["shift"], b["examples"], **common)
        _write_parquet(tab, output.conformal)
        _write_parquet(tr, output.traces)
        log.info("%d band/controller rows; %d example-trace rows of %d episodes", len(tab), len(tr),
                 tr["episode_id"].nunique())
        _prov(output.conformal, input, params, "conformal")
        _prov(output.traces, input, params, "conformal")


def online(input, output, params, log_files):
    """Online-response shards + monitors → one summary row per (response, monitor, layer)."""
    with logging_to(log_files[0]):
        from earlywarn.analysis.online import online_table

        c = _cfg(params)
        det, tau = detector_settings(c)
        tab = online_table(_traces, c["online_shards"], input.monitors, c["labels"]["horizon_k"],
                           c["labels"]["band_factor"], c["warnings"]["window_factor"], det, tau)
        _write_parquet(tab, output.online)
        log.info("%d online-response summaries", len(tab))
        _prov(output.online, input, params, "online")


def demos(input, output, params, log_files):
    """Scripted-expert demonstrations of one task (one part of its init states) → ``output.demos``."""
    with logging_to(log_files[0]):
        from earlywarn.training.demos import record_task

        wc = params.wildcards
        log.info("demos: %s", json.dumps(record_task(_cfg(params), int(wc["task"]), output.demos, part=int(wc["part"]))))


def train_bc(input, output, params, log_files):
    """Demonstrations → behaviour-cloned mini-VLA checkpoint (+ its provenance record)."""
    with logging_to(log_files[0]):
        from earlywarn.training.train import train_policy as train

        log.info("train_bc: %s", json.dumps(train(_cfg(params), list(input.demos), output.ckpt, output.prov), default=str))


def dagger_rollouts(input, output, params, log_files):
    """DAgger round ``round``, task ``task``: the checkpoint drives, the expert labels → ``output.frames``."""
    with logging_to(log_files[0]):
        from earlywarn.training.train import dagger_rollouts as roll

        wc = params.wildcards
        log.info("dagger_rollouts: %s", json.dumps(roll(_cfg(params), input.ckpt, int(wc["task"]), int(wc["round"]),
                                                        output.frames)))


def train_dagger(input, output, params, log_files):
    """The previous checkpoint + demos + DAgger frames so far → the checkpoint after round ``next``."""
    with logging_to(log_files[0]):
        from earlywarn.training.train import train_dagger as train

        log.info("train_dagger: %s", json.dumps(train(_cfg(params), input.prev, list(input.demos), list(input.dagger),
                                                       int(params.wildcards["next"]) - 1, output.ckpt, output.prov),
                                                 default=str))


def train_policy(input, output, params, log_files):
    """Publish the last training stage's checkpoint as ``policy.pt`` (+ provenance)."""
    with logging_to(log_files[0]):
        from earlywarn.training.train import publish_policy

        log.info("train_policy: %s from %s", publish_policy(input.stage_ckpt, input.stage_prov, output.ckpt,
                                                              output.prov), input.stage_ckpt)


def paper(input, output, params, log_files):
    """Intermediate tables → one paper output (``params.name`` selects the registry entry)."""
    with logging_to(log_files[0]):
        from earlywarn.collect.shifts import shift_labels
        from earlywarn.paper.registry import build

        inputs = {k: list(v) if isinstance(v, list) else [v] for k, v in input.items() if k != "code"}
        rows = build(params.name, inputs, [output.out], _cfg(params), shift_labels())
        extra = {"row_shards": rows}
        files = source_files(sorted({s for ss in rows.values() for s in ss}))
        if files:
            extra["source_files"] = files
        _prov(output.out, input, params, f"paper_{params.name}", extra)
