"""What the trace contract's checks cost on load (issue 45): the label stage's time with the checks
on, and the part of it spent inside them, on real shards and on a synthetic study of reference size.

    .venv/bin/python benchmarks/trace_checks.py --quick /path/to/quick-study [--synthetic DIR]
        [--repeat 5] [--out benchmarks/results/trace_checks.md]

``--quick``: the work directory of a finished ``snakemake --configfile config/quick.yaml`` run
(its ``results/rollouts`` are real LIBERO rollouts). ``--synthetic``: where to write (or reuse) a
synthetic study with the reference study's layout (``config.yaml``'s collections: 55 shards, 735
episodes) and episodes of 220..520 steps, 4 layers like the mini-VLA's (d = 16: the label stage
reads no activation, only the files' headers), frames on.

The label stage is the two rules of ``workflow/rules/label.smk`` the DAG runs per collection:
``events`` (the detectors read ``world.parquet``) and ``label`` (once per K of ``labels.k_sweep``),
called here through the same stage functions (``earlywarn.stages.events`` / ``label``), outputs
in a temporary directory. Each round runs them once with the checks on and once with the checks
off (the contract's problem generators left unconsumed; the checksums, which predate the
contract, stay on), in alternating order; the time inside the checks is measured directly
(around :func:`earlywarn.traces.contract.raise_first`, by generator). Target: the checks cost
<= 5 % of the label stage's time. Also: the full ``check_shard`` (every file's content, what
``earlywarn audit --shards`` runs) per shard, and the physical ranges the real shards span.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from earlywarn import stages  # noqa: E402
from earlywarn.traces import contract  # noqa: E402

CHECKS = ("manifest_problems", "table_problems", "header_problems")
_ORIG = contract.raise_first
TIMES: dict = defaultdict(float)
STATE = {"on": True, "stage": ""}


def _timed_raise_first(problems):
    name = getattr(getattr(problems, "gi_code", None), "co_name", "")
    if name in CHECKS and not STATE["on"]:
        return None                     # checks off: the generator is never run
    t0 = time.perf_counter()
    try:
        return _ORIG(problems)
    finally:
        dt = time.perf_counter() - t0
        TIMES[name if name in CHECKS else "checksums"] += dt
        if name in CHECKS:
            TIMES["stage:" + STATE["stage"]] += dt


contract.raise_first = _timed_raise_first


def collections(cfg: dict, root: Path) -> dict:
    from earlywarn.traces.shard import shard_dir

    pol = cfg["policy"]["backend"]
    return {name: [str(shard_dir(root, pol, s, t, col["seed"])) for s in col["shifts"] for t in cfg["env"]["tasks"]]
            for name, col in cfg["collections"].items()}


def label_stage(cfg: dict, cols: dict, out: Path) -> dict:
    """Run events + label (every K of k_sweep) for every collection; {stage: wall s}."""
    lab = dict(cfg["labels"], audit_file=None)
    wall = defaultdict(float)
    for name, shards in cols.items():
        ev = out / f"events_{name}.parquet"
        STATE["stage"] = "events"
        t0 = time.perf_counter()
        stages.events(stages.Named(shards=shards), stages.Named(events=str(ev)),
                      stages.Named(collection=name, cfg={"labels": lab}), [str(out / f"events_{name}.log")])
        wall["events"] += time.perf_counter() - t0
        for k in sorted(set(lab.get("k_sweep") or []) | {lab["horizon_k"]}):
            STATE["stage"] = "label"
            t0 = time.perf_counter()
            stages.label(stages.Named(shards=shards, events=str(ev)),
                         stages.Named(labels=str(out / f"labels_{name}_K{k}.parquet")),
                         stages.Named(collection=name, cfg={"labels": dict(lab, horizon_k=k)}),
                         [str(out / f"label_{name}.log")])
            wall["label"] += time.perf_counter() - t0
    return dict(wall)


def measure(cfg: dict, cols: dict, repeat: int) -> dict:
    """Alternating rounds with the checks on and off (after one warm-up round)."""
    runs = {"on": [], "off": []}
    with tempfile.TemporaryDirectory(prefix="trace-checks-") as tmp:
        STATE["on"] = True
        label_stage(cfg, cols, Path(tmp))               # warm-up: imports, page cache
        for i in range(repeat):
            for mode in (("on", "off") if i % 2 == 0 else ("off", "on")):
                STATE["on"] = mode == "on"
                TIMES.clear()
                wall = label_stage(cfg, cols, Path(tmp))
                runs[mode].append({"wall": wall, "total": sum(wall.values()), "checks": dict(TIMES)})
    STATE["on"] = True
    return runs


def full_checks(paths) -> list[float]:
    out = []
    for p in paths:
        t0 = time.perf_counter()
        probs = list(contract.shard_problems(p))
        out.append(time.perf_counter() - t0)
        if probs:
            raise SystemExit(f"trace_checks: {p} fails the contract: {probs[0]}")
    return out


def ranges(paths) -> list[tuple]:
    """(column, min, max) over the real shards of the columns with a physical range."""
    import pandas as pd
    import pyarrow.parquet as pq

    st = pd.concat([pq.read_table(Path(p) / contract.STEPS).to_pandas() for p in paths])
    wd = pd.concat([pq.read_table(Path(p) / contract.WORLD).to_pandas() for p in paths])
    q = np.sqrt((st[contract.QUAT_COLS].astype(float) ** 2).sum(axis=1))
    out = [(f"steps {c}", st[c].min(), st[c].max()) for c in contract.ROBOT_STATE_COLS[:3] + ["finger_0", "finger_1"]]
    out.append(("steps norm(eef_q) - 1", float((q - 1).min()), float((q - 1).max())))
    out += [(f"world {c}", wd[c].min(), wd[c].max()) for c in ("eef_x", "eef_y", "eef_z", "finger")]
    for a in "xyz":
        cs = [c for c in wd.columns if c.startswith("pos_") and c.endswith(f"_{a}")]
        out.append((f"world pos_<object>_{a}", wd[cs].min().min(), wd[cs].max().max()))
    for f in ("dist", "reach"):
        cs = [c for c in wd.columns if c.startswith("g") and c.endswith(f"_{f}")]
        out.append((f"world g<i>_{f}", wd[cs].min().min(), wd[cs].max().max()))
    return out


def synthetic_study(root: Path) -> tuple[dict, list]:
    from earlywarn.config import load_config
    from earlywarn.traces.synthetic import write_study

    cfg = load_config(None)
    rollouts = root / "results" / "rollouts"
    cols = collections(cfg, rollouts)
    paths = sorted({p for v in cols.values() for p in v})
    if not all((Path(p) / "manifest.json").is_file() for p in paths):
        t0 = time.perf_counter()
        write_study(rollouts, cfg, layers=(0, 1, 2, 3), d=16, steps_range=(220, 520))
        print(f"trace_checks: wrote the synthetic study under {root} in {time.perf_counter() - t0:.0f} s", flush=True)
    return cfg, cols


def quick_study(work: Path) -> tuple[dict, dict]:
    """The quick study's config, layered as the workflow layers it, and its collections' shards."""
    from earlywarn.config import load_config, study_config

    cfg = load_config(study_config(REPO / "config.yaml", [REPO / "config" / "quick.yaml"]))
    return cfg, collections(cfg, work / "results" / "rollouts")


def summarise(name: str, runs: dict) -> dict:
    on, off = runs["on"], runs["off"]
    med = statistics.median
    checks = [sum(v for k, v in r["checks"].items() if k in CHECKS) for r in on]
    per = {st: med([r["checks"].get("stage:" + st, 0.0) / r["wall"][st] for r in on]) for st in ("events", "label")}
    by = {k: med([r["checks"].get(k, 0.0) for r in on]) for k in CHECKS + ("checksums",)}
    return {"name": name, "on": med([r["total"] for r in on]), "off": med([r["total"] for r in off]),
            "events": med([r["wall"]["events"] for r in on]), "label": med([r["wall"]["label"] for r in on]),
            "checks": med(checks), "by": by, "n": len(on), "per": per,
            "spread_on": (min(r["total"] for r in on), max(r["total"] for r in on)),
            "spread_checks": (min(checks), max(checks))}


def rows_of(paths) -> tuple[int, int]:
    import json

    ms = [json.loads((Path(p) / "manifest.json").read_text()) for p in paths]
    return sum(m["n_episodes"] for m in ms), sum(m["n_rows"] for m in ms)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", required=True, help="work directory of a finished config/quick.yaml study")
    ap.add_argument("--synthetic", default=None, help="directory for the synthetic reference-size study")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the markdown report here")
    a = ap.parse_args(argv)
    import logging

    logging.disable(logging.INFO)
    load0 = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no", "--",
                                 "src", "workflow", "Snakefile", "benchmarks/*.py", "tests"],
                                capture_output=True, text=True).stdout.strip())
    studies = []
    qcfg, qcols = quick_study(Path(a.quick))
    qpaths = sorted({p for v in qcols.values() for p in v})
    studies.append(("quick study (real LIBERO rollouts)", qcfg, qcols, qpaths))
    if a.synthetic:
        scfg, scols = synthetic_study(Path(a.synthetic))
        studies.append(("synthetic, reference layout", scfg, scols, sorted({p for v in scols.values() for p in v})))
    results, fulls, shapes = [], [], []
    for name, cfg, cols, paths in studies:
        print(f"trace_checks: {name}: {len(paths)} shards", flush=True)
        shapes.append((name, len(paths), *rows_of(paths), sum(len(cfg["labels"].get("k_sweep") or [1]) for _ in cols),
                       len(cols)))
        results.append(summarise(name, measure(cfg, cols, a.repeat)))
        fulls.append(full_checks(paths))
    rng = ranges(qpaths)
    load1 = os.getloadavg()
    lines = [
        "# trace_checks — what the trace contract's checks cost on load (issue 45)", "",
        f"Command: `.venv/bin/python benchmarks/trace_checks.py --quick {a.quick}"
        + (f" --synthetic {a.synthetic}" if a.synthetic else "") + f" --repeat {a.repeat}"
        + (f" --out {a.out}`" if a.out else "`"), "",
        f"- started {started}; machine: {platform.node()}, {os.cpu_count()} CPUs; load average before "
        f"{load0[0]:.2f}, after {load1[0]:.2f}",
        f"- commit: {commit}{' (code differs from it: dirty)' if dirty else ''}",
        "- label stage = `stages.events` + `stages.label` (every K of `labels.k_sweep`) for every collection, "
        "in-process (no Snakemake or interpreter start-up in the denominator); medians of "
        f"{a.repeat} rounds with the checks on and {a.repeat} with them off, alternating, after a warm-up round",
        "", "| study | shards | episodes | rows | label jobs | events jobs |", "| --- | --- | --- | --- | --- | --- |"]
    for name, ns, ne, nr, nl, nc in shapes:
        lines.append(f"| {name} | {ns} | {ne} | {nr:,} | {nl} | {nc} |")
    lines += ["", "| study | label stage, checks on (s) | of it: events / label (s) | checks off (s) | "
              "time inside the checks (s) | checks / label stage | on - off | target ≤ 5 % |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        frac = r["checks"] / r["on"]
        lines.append(f"| {r['name']} | {r['on']:.3f} (range {r['spread_on'][0]:.3f}..{r['spread_on'][1]:.3f}) | "
                     f"{r['events']:.3f} / {r['label']:.3f} | {r['off']:.3f} | {r['checks']:.4f} "
                     f"(range {r['spread_checks'][0]:.4f}..{r['spread_checks'][1]:.4f}) | **{100 * frac:.2f} %** | "
                     f"{100 * (r['on'] - r['off']) / r['on']:+.1f} % | {'met' if frac <= 0.05 else 'NOT met'} |")
    lines += ["", "Per rule (median of the rounds' checks / that rule's time): "
              + "; ".join(f"{r['name']}: events {100 * r['per']['events']:.2f} %, label {100 * r['per']['label']:.2f} %"
                          for r in results)]
    lines += ["", "Inside the checks, by part (median s, checks on): "
              + "; ".join(f"{r['name']}: " + ", ".join(f"{k} {v:.4f}" for k, v in r["by"].items()) for r in results)
              + " (`checksums`: the sha256 of the files read, which the readers verified before the contract too; "
              "not counted as checks).", "",
              "Full check (`check_shard`: every file's content, activations included; what `earlywarn audit "
              "--shards` runs), per shard: "
              + "; ".join(f"{n}: median {statistics.median(f):.3f} s, max {max(f):.3f} s, "
                          f"total {sum(f):.2f} s" for (n, *_), f in zip(studies, fulls)), "",
              "Physical ranges the quick study's real shards span (the contract's bounds: "
              f"end effector {contract.WORKSPACE}, objects {contract.OBJECT_BOX}, |finger| ≤ {contract.FINGER_LIMIT}, quaternion within "
              f"{contract.QUAT_TOL} of unit norm, distances in [0, {contract.DIST_MAX}]):", "",
              "| column | min | max |", "| --- | --- | --- |"]
    lines += [f"| {c} | {lo:.6g} | {hi:.6g} |" for c, lo, hi in rng]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
