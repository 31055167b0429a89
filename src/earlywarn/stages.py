"""One function per offline Snakemake rule (label, split, fit, score, metrics, bootstrap,
warnings, and each paper output). Rules call these from a one-line ``run:`` block::

    run:
        stages.fit(input, output, params, log)

Each reads its inputs, calls the library (``labels``, ``splits``, ``monitors``, ...), writes its
output(s) and a ``<output>.prov.json`` record next to the first output (git state, config values
that reached it + hash, sha256 of every input, versions, rule, command, and the trace shards
the numbers came from). Heavy imports happen inside the functions so that importing this module
at Snakefile parse time costs nothing.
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
        for k, v in named.items():
            setattr(self, k, v)

    def get(self, k, default=None):
        return getattr(self, k, default)


@contextlib.contextmanager
def _logging_to(path):
    """Send the ``earlywarn`` logger (and tqdm, via stderr) to the rule's log file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(path, "w")
    handler = logging.StreamHandler(fh)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("earlywarn")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    old_err = sys.stderr
    sys.stderr = fh
    t0 = time.time()
    try:
        yield
        log.info("done in %.2f s", time.time() - t0)
    except BaseException:
        log.exception("failed after %.2f s", time.time() - t0)
        raise
    finally:
        sys.stderr = old_err
        root.removeHandler(handler)
        fh.close()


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


def _all_inputs(input) -> list[str]:
    return [str(x) for x in input]


def _prov(output_path, input, params, rule: str, extra: Mapping | None = None) -> None:
    """Write the provenance record of ``output_path`` (one path or a list; the record goes next
    to the first). ``config`` holds the config values that reached the output: this rule's
    ``params.cfg`` merged over those recorded by every input's own sidecar (so a table's record
    also names e.g. ``labels.negative_cap``, which reached it through the monitors)."""
    from .config import config_hash, deep_merge
    from .provenance import collect, write_json
    from .trace import sha256_file

    outs = [output_path] if isinstance(output_path, (str, Path)) else list(output_path)
    outs = [o for o in outs if not str(o).endswith(".prov.json")]
    own = dict(params.get("cfg", {})) if hasattr(params, "get") else {}
    upstream: dict = {}
    shards = set()
    for p in _all_inputs(input):
        pp = Path(p)
        if pp.is_dir() and (pp / "manifest.json").is_file():
            shards.add(str(pp))
        side = Path(str(p) + ".prov.json")
        if side.is_file():
            with open(side) as fh:
                up = json.load(fh)
            shards.update(up.get("shards", []))
            upstream = deep_merge(upstream, up.get("config", {}))
    cfg = deep_merge(upstream, own)
    rec = collect(config_subset=cfg, inputs=_files(_all_inputs(input)), rule=rule,
                  command=" ".join(sys.argv), extra=dict(extra or {}))
    rec["config_own"] = own
    rec["config_own_hash"] = config_hash(own)
    rec["rebuild"] = f"snakemake {outs[0]}"
    rec["outputs"] = {str(o): sha256_file(o) for o in outs if Path(o).is_file()}
    rec.setdefault("shards", sorted(shards))
    rec["workdir"] = str(Path.cwd())   # recorded paths are relative to this directory
    write_json(prov_path(outs[0]), rec)


def prov_path(output: str | Path) -> Path:
    """Where the provenance record of ``output`` lives (``x.tex`` → ``x.prov.json``,
    other files → ``<file>.prov.json``)."""
    p = Path(output)
    if p.suffix in (".tex", ".pdf", ".png"):
        return p.with_suffix(".prov.json")
    return Path(str(p) + ".prov.json")


def parse_time_layers(paths: Iterable[str]) -> tuple[list[int] | None, str]:
    """Layers held by every already-existing shard among ``paths`` (manifests only; cheap)."""
    found, source = None, ""
    for p in paths:
        m = Path(p) / "manifest.json"
        if m.is_file():
            with open(m) as fh:
                layers = sorted(int(x) for x in json.load(fh).get("layers", []))
            found = layers if found is None else sorted(set(found) & set(layers))
            source = source or f"the traces ({p})"
    return found, source


def with_k(cfg: Mapping, k) -> dict:
    """``cfg`` (a config subset) with ``labels.horizon_k`` = ``k``: the horizon of an offline
    rule is the ``{k}`` wildcard of its paths, not a global."""
    import copy

    out = copy.deepcopy(dict(cfg))
    out.setdefault("labels", {})["horizon_k"] = int(k)
    return out


def _cfg(params) -> dict:
    return dict(params.cfg)


def _traces(paths):
    from .traces import TraceSet

    return TraceSet(list(paths))


def _verify_layers(ts, layers) -> None:
    """Check the sha256 of every shard's activation file of ``layers`` against its manifest
    (a ``TraceError`` naming the file otherwise) before a stage reads them."""
    import time

    t0 = time.perf_counter()
    for layer in layers:
        ts.verify_layer(layer)
    log.info("verified the activation checksums of %d layer(s) in %d shard(s) in %.1f s",
             len(layers), len(ts.paths), time.perf_counter() - t0)


def _labels_with_collection(paths: Mapping[str, str]):
    import pandas as pd

    frames = []
    for name, p in paths.items():
        f = pd.read_parquet(p)
        f["collection"] = name
        frames.append(f)
    return pd.concat(frames, ignore_index=True)


def _resolve_layers(cfg: dict, available, key: str = "capture") -> list[int]:
    """``capture.layers`` (fit/score) or ``paper.layers`` (tables) against the traces' layers."""
    from .config import check_layers

    available = sorted(set(int(a) for a in available))
    full = {"capture": {"layers": cfg.get("capture", {}).get("layers", "all")},
            "paper": {"layers": cfg.get("paper", {}).get("layers", "all") if key == "paper" else "all"}}
    out = check_layers(full, available, "the traces")
    if key == "capture" and full["capture"]["layers"] != "all":
        out = sorted(full["capture"]["layers"])
    if key == "paper" and full["paper"]["layers"] == "all" and full["capture"]["layers"] != "all":
        out = sorted(set(full["capture"]["layers"]) & set(available))
    return out


# ---------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------
def label(input, output, params, log_files):
    """Shards of one collection → label table (one row per step, see :mod:`earlywarn.labels`)."""
    with _logging_to(log_files[0]):
        from .labels import label_steps

        c = _cfg(params)["labels"]
        ts = _traces(input.shards)
        steps = ts.steps.copy()
        steps["shard"] = [str(ts.paths[i]) for i in steps["shard"]]
        lab = label_steps(ts.episodes, steps, c["horizon_k"], c["band_factor"], c["post_failure"])
        lab["collection"] = params.collection
        Path(output.labels).parent.mkdir(parents=True, exist_ok=True)
        lab.to_parquet(output.labels, index=False)
        log.info("%d steps, roles %s", len(lab), lab["role"].value_counts().to_dict())
        _prov(output.labels, input, params, "label", {"shards": sorted(str(p) for p in ts.paths),
                                                      "layers": ts.layers, "d": ts.d, "site": ts.site})


def split(input, output, params, log_files):
    """Label tables → split JSON of one protocol (folds × fit/calibrate/evaluate episode ids)."""
    with _logging_to(log_files[0]):
        from .splits import DISJOINT, check_disjoint, make_split, save_split

        cfg = _cfg(params)
        spec = cfg["protocols"][params.protocol]
        labs = _labels_with_collection({c: p for c, p in zip(params.collections, input.labels)})
        eps = labs.drop_duplicates("episode_id")
        by = {c: eps[eps["collection"] == c] for c in params.collections}
        sp = make_split(params.protocol, spec, by, cfg["fit"]["shift"], cfg["fit"]["clean_successes"])
        if params.protocol in DISJOINT:
            check_disjoint(sp, eps)
        for f in sp["folds"]:
            log.info("fold %s: fit %d, calibrate %d, evaluate %d episodes", f["name"], len(f["fit"]),
                     len(f["calibrate"]), len(f["evaluate"]))
        save_split(output.split, sp)
        _prov(output.split, input, params, "split")


def fit(input, output, params, log_files):
    """Split + labels + fit-collection shards → every monitor of every layer (one ``.npz``)."""
    with _logging_to(log_files[0]):
        import numpy as np
        import pandas as pd
        from tqdm import tqdm

        from .labels import fit_subset
        from .monitors import LogisticProbe, MeanDirection, MonitorMeta, save_monitors
        from .splits import load_split

        cfg = _cfg(params)
        sp = load_split(input.split)
        lab = pd.read_parquet(input.labels)
        ts = _traces(input.shards)
        index = {str(p): i for i, p in enumerate(ts.paths)}
        layers = _resolve_layers(cfg, ts.layers, "capture")
        K = cfg["labels"]["horizon_k"]
        _verify_layers(ts, layers)
        mons = []
        for fold in sp["folds"]:
            fe = lab[lab["episode_id"].isin(set(fold["fit"])) & lab["keep"]]
            sub = fit_subset(fe, None, cfg["labels"]["negative_cap"], cfg["labels"]["seed"])
            g_dir = ts.offsets[fe["shard"].map(index).to_numpy(int)] + fe["row"].to_numpy(np.int64)
            g_log = ts.offsets[sub["shard"].map(index).to_numpy(int)] + sub["row"].to_numpy(np.int64)
            log.info("fold %s: %d episodes, %d direction rows, logistic %d pos / %d neg rows",
                     fold["name"], fe["episode_id"].nunique(), len(fe), int(sub["y"].sum()),
                     int(len(sub) - sub["y"].sum()))
            eps = sorted(fe["episode_id"].unique())
            for layer in tqdm(layers, desc=f"fit {params.protocol}/{fold['name']}", unit="layer"):
                def meta():
                    return MonitorMeta(policy=ts.policy, site=ts.site, layer=int(layer), d=ts.d, K=K,
                                       protocol=params.protocol, fold=fold["name"], fit_episodes=eps)
                md = MeanDirection(meta()).fit_blocks(ts.iter_blocks(layer, g_dir), ~fe["success"].to_numpy(bool),
                                                      fe["episode_id"].to_numpy())
                X = ts.gather(layer, g_log)
                lp = LogisticProbe(meta(), C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"])
                lp.fit(X, sub["y"].to_numpy(), copy=False)
                del X
                for m in (md, lp):
                    if not m.defined_:
                        log.warning("layer %d fold %s: %s undefined: %s", layer, fold["name"], m.kind, m.reason_)
                mons += [md, lp]
        save_monitors(output.monitors, mons)
        _prov(output.monitors, input, params, "fit", {"layers": layers})


def score(input, output, params, log_files):
    """Monitors + split + labels + calibrate/evaluate shards → per-step score table."""
    with _logging_to(log_files[0]):
        import pandas as pd

        from .evaluate import score_split
        from .monitors import load_monitors
        from .splits import load_split

        mons = load_monitors(input.monitors)
        K = int(_cfg(params)["labels"]["horizon_k"])
        other = sorted({int(m.meta.K) for m in mons} - {K})
        if other:       # one K everywhere: monitors fitted at another horizon are refused
            raise ValueError(f"score: {input.monitors} holds monitors fitted with K={other[0]}, "
                             f"evaluation uses K={K}")
        sp = load_split(input.split)
        lab = pd.concat([pd.read_parquet(p) for p in input.labels], ignore_index=True)
        lab = lab.drop_duplicates(["episode_id", "t"])
        ts = _traces(input.shards)
        layers = sorted({int(m.meta.layer) for m in mons})
        _verify_layers(ts, layers)
        df = score_split(ts, lab, sp, mons, layers, progress=True)
        Path(output.scores).parent.mkdir(parents=True, exist_ok=True)
        df.to_parquet(output.scores, index=False)
        log.info("%d scored rows, %d layers, disagreement %s", len(df), len(layers),
                 "present" if ts.has_disagreement else "absent")
        _prov(output.scores, input, params, "score", {"layers": layers})


def metrics(input, output, params, log_files):
    """Score table → AUROC/AUPRC/prevalence table."""
    with _logging_to(log_files[0]):
        import pandas as pd

        from .evaluate import metrics_table

        m = metrics_table(pd.read_parquet(input.scores), params.protocol)
        m.to_parquet(output.metrics, index=False)
        _prov(output.metrics, input, params, "metrics")


def bootstrap(input, output, params, log_files):
    """Score table → episode-bootstrap intervals + task/seed summaries."""
    with _logging_to(log_files[0]):
        import pandas as pd

        from .bootstrap import bootstrap_table

        c = _cfg(params)["bootstrap"]
        b = bootstrap_table(pd.read_parquet(input.scores), c["draws"], c["level"], c["seed"], params.protocol)
        b.to_parquet(output.bootstrap, index=False)
        _prov(output.bootstrap, input, params, "bootstrap")


def warnings_replay(input, output, params, log_files):
    """Score table → offline replay of the warning controller (every monitor column)."""
    with _logging_to(log_files[0]):
        import pandas as pd

        from .alarms import warning_table
        from .evaluate import monitor_columns

        c = _cfg(params)
        sc = pd.read_parquet(input.scores)
        w = c["warnings"]
        tab = warning_table(sc, monitor_columns(sc), c["labels"]["horizon_k"], w["percentile"],
                            w["consecutive"], w["active_steps"], w["cooldown"], w["window_factor"])
        tab.to_parquet(output.warnings, index=False)
        _prov(output.warnings, input, params, "warnings")


def paper(input, output, params, log_files):
    """Intermediate tables → one paper output (``params.name`` selects the writer)."""
    with _logging_to(log_files[0]):
        from . import tables

        tables.build(params.name, input, output, _cfg(params))
        rows = tables.LAST_SOURCES.get(params.name, {})
        _prov(list(output), input, params, f"paper_{params.name}", {"row_shards": rows})
