"""Issue 45's five corruptions rerun through the real DAG: each must stop the study with one line
naming the shard, the file, the column and the first bad row, and leave no output of the stage
that read it.

    .venv/bin/python benchmarks/trace_corruptions.py [--out benchmarks/results/trace_corruptions.md]
        [--cases nan_activation,world_short,...] [--no-healthy]

For every case: a fresh work directory with a frozen copy of the workflow
(``tests/offline_fixtures.frozen_repo``), the issue's tiny config (tasks 0 and 1; collections main
(seed 7, resets [0, 10]), test (seed 8, [20, 30]), calib (seed 9, [40, 46]) with the four shifts,
calib clean only; ``labels: {horizon_k: 5, k_sweep: [5]}``, ``bootstrap: {draws: 100}``), synthetic
shards written by ``earlywarn synthetic results/rollouts --config tiny.yaml`` (after a
placeholder policy checkpoint, so the rollout rule has nothing to do), one value of one shard
(``occlusion/task0/seed7``) corrupted and the manifest's sha256 updated so the checksum passes,
then the default target: ``snakemake --cores 2 --configfile tiny.yaml``. Recorded: the exit
status, the ``trace:`` lines of the output, the rule that failed and whether any of its outputs
(or their provenance records) exist. ``healthy``: the same without a corruption (exit 0).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from offline_fixtures import TINY, frozen_repo, write_config  # noqa: E402

BIN = Path(sys.executable).parent
SHARD = Path("results/rollouts/minivla/occlusion/task0/seed7")


def _rehash(shard: Path, rel: str) -> None:
    from earlywarn.traces.shard import sha256_file

    m = json.loads((shard / "manifest.json").read_text())
    m["files"][rel] = sha256_file(shard / rel)
    (shard / "manifest.json").write_text(json.dumps(m))


def _edit(shard: Path, rel: str, fn) -> None:
    tab = pq.read_table(shard / rel)
    pq.write_table(fn(tab), shard / rel)
    _rehash(shard, rel)


def _set(tab: pa.Table, col: str, row: int, value) -> pa.Table:
    vals = tab.column(col).to_pylist()
    vals[row] = value
    i = tab.column_names.index(col)
    return tab.set_column(i, tab.schema.field(i), pa.array(vals, tab.column(col).type))


def nan_activation(sh: Path) -> str:
    a = np.load(sh / "activations/L01.npy")
    a[3, 0] = np.nan
    np.save(sh / "activations/L01.npy", a)
    _rehash(sh, "activations/L01.npy")
    return "NaN in `activations/L01.npy` (row 3, column 0)"


def world_short(sh: Path) -> str:
    _edit(sh, "world.parquet", lambda t: t.slice(0, t.num_rows - 7))
    return "`world.parquet` 7 rows short of `steps.parquet`"


def world_nan(sh: Path) -> str:
    _edit(sh, "world.parquet", lambda t: _set(t, "eef_z", 12, float("nan")))
    return "NaN in `world.parquet` `eef_z`, row 12"


def world_inf(sh: Path) -> str:
    _edit(sh, "world.parquet", lambda t: _set(t, "pos_block_1_z", 20, float("inf")))
    return "inf in `world.parquet` `pos_block_1_z` (the synthetic scene's object), row 20"


def steps_nan(sh: Path) -> str:
    _edit(sh, "steps.parquet", lambda t: _set(t, "eef_x", 30, float("nan")))
    return "NaN in `steps.parquet` `eef_x`, row 30"


CASES = {"nan_activation": nan_activation, "world_short": world_short, "world_nan": world_nan,
         "world_inf": world_inf, "steps_nan": steps_nan}


def run_case(name: str, fn) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"corrupt-{name}-"))
    try:
        snakefile = frozen_repo(work / "_workflow")
        cfg = json.loads(json.dumps(TINY))
        conf = write_config(work, cfg)
        ckpt = work / cfg["policy"]["minivla"]["checkpoint"]
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        ckpt.write_bytes(b"placeholder checkpoint\n")
        old = time.time() - 3600
        os.utime(ckpt, (old, old))
        subprocess.run([str(BIN / "earlywarn"), "synthetic", "results/rollouts", "--config", str(conf)], cwd=work,
                       check=True, capture_output=True, text=True)
        what = fn(work / SHARD) if fn else "none (healthy shards)"
        t0 = time.time()
        res = subprocess.run([str(BIN / "snakemake"), "--snakefile", str(snakefile), "--directory", str(work),
                              "--cores", "2", "--configfile", str(conf)], capture_output=True, text=True,
                             env=dict(os.environ, PYTHONHASHSEED="0"), timeout=1800)
        wall = time.time() - t0
        out = res.stdout + res.stderr
        lines = sorted({ln.strip() for ln in out.splitlines() if "trace: " in ln and "TraceError" not in ln})
        lines = sorted({ln[ln.index("trace: "):] for ln in lines})
        failed = re.findall(r"Error in rule (\w+):", out)
        outputs = []
        for block in re.findall(r"Error in rule \w+:(.*?)(?:\n\s*\n|$)", out, re.S):
            m = re.search(r"output: (.*)", block)
            if m:
                outputs += [o.strip() for o in m.group(1).split(",")]
        left = [o for o in outputs if (work / o).exists() or (work / (o + ".prov.json")).exists()]
        return {"case": name, "what": what, "rc": res.returncode, "lines": lines, "failed": sorted(set(failed)),
                "outputs": outputs, "left": left, "wall": wall,
                "tail": out[-1500:] if res.returncode == 0 and fn else ""}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--no-healthy", action="store_true", help="skip the uncorrupted run")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    todo = ([] if a.no_healthy else [("healthy", None)]) + [(c, CASES[c]) for c in a.cases.split(",") if c]
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    if subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no", "--", "src",
                       "workflow", "Snakefile", "benchmarks/*.py", "tests"], capture_output=True, text=True).stdout.strip():
        commit += " (code differs from it: dirty)"
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    results = []
    for name, fn in todo:
        print(f"trace_corruptions: {name} ...", flush=True)
        r = run_case(name, fn)
        results.append(r)
        print(f"  exit {r['rc']}, {len(r['lines'])} trace line(s), failed rules {r['failed']}, "
              f"outputs left {r['left']}, {r['wall']:.0f} s", flush=True)
    ok = []
    lines = ["# trace_corruptions — issue 45's five corruptions through the real DAG", "",
             f"Command: `.venv/bin/python benchmarks/trace_corruptions.py"
             + (f" --out {a.out}`" if a.out else "`"), "",
             f"- started {started}; commit {commit}; synthetic shards by `earlywarn synthetic` for the issue's tiny "
             "config, one value of `occlusion/task0/seed7` corrupted (checksum updated), then "
             "`snakemake --cores 2 --configfile tiny.yaml` (the default target)", "",
             "| case | corruption | exit | failed rule | its outputs left | stops with one line | wall (s) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        good = (r["rc"] == 0 and not r["lines"]) if r["case"] == "healthy" else \
            (r["rc"] != 0 and len(r["lines"]) == 1 and bool(r["failed"]) and not r["left"])
        ok.append(good)
        lines.append(f"| {r['case']} | {r['what']} | {r['rc']} | {', '.join(r['failed']) or '-'} | "
                     f"{', '.join(r['left']) or 'none'} | {'yes' if good else 'NO'} | {r['wall']:.0f} |")
    lines += ["", "The lines (paths inside the temporary work directory):", ""]
    for r in results:
        for ln in r["lines"]:
            lines.append(f"- {r['case']}: `{ln}`")
        if r["tail"]:
            lines.append(f"- {r['case']}: exit 0, output tail: `{r['tail'][-300:]}`")
    lines += ["", f"**{sum(ok)} of {len(ok)} as asked**" + ("" if all(ok) else " (NOT all)")]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())
