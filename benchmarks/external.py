"""Imported sources against issue 40's targets: the pi0 import <= 30 s, its whole table <= 10 min.

    nice -n 10 .venv/bin/python benchmarks/external.py [--config config/external/pi0_libero.yaml ...]
        [--md benchmarks/results/external.md]

For each config: (1) the import alone, the library call the import rule makes
(``earlywarn.sources.importer.import_source``), timed in this process on the config's source; (2) the
whole DAG of the config's outputs (``snakemake --cores 2 --directory <fresh dir>``: import, events,
labels, splits, fit, score, metrics, bootstrap, conformal, paper), wall time, in a fresh working
directory so nothing is cached; its per-stage wall times from the rules' benchmark files
(``earlywarn runtimes``). Both on this machine, one run.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"import_s": 30.0, "table_s": 600.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", nargs="+", default=["config/external/pi0_libero.yaml",
                                                     "config/external/pi05_robocasa.yaml"])
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--md", default=None)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    import yaml

    from earlywarn.config import repo_path
    from earlywarn.provenance import git_state
    from earlywarn.sources.importer import import_source

    rows, stages = [], {}
    for cf in args.config:
        cfg = yaml.safe_load((ROOT / cf).read_text())
        (name, col), = cfg["collections"].items()
        src = col["source"]
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            summary = import_source(src["format"], repo_path(src["path"]), Path(tmp) / "shard", src["policy"], name)
            t_import = time.perf_counter() - t0
        work = Path(tempfile.mkdtemp(prefix="ew-external-"))
        t0 = time.perf_counter()
        res = subprocess.run([str(Path(sys.executable).with_name("snakemake")), "--snakefile", str(ROOT / "Snakefile"),
                              "--directory", str(work), "--cores", str(args.cores), "--configfile", str(ROOT / cf)],
                             capture_output=True, text=True, env=dict(os.environ, PYTHONHASHSEED="0"))
        t_table = time.perf_counter() - t0
        if res.returncode != 0:
            print(res.stdout[-3000:], res.stderr[-3000:], file=sys.stderr)
            return 1
        rt = subprocess.run([str(Path(sys.executable).with_name("earlywarn")), "runtimes", "--logs", str(work / "logs"),
                             "--results", str(work / "results")], capture_output=True, text=True)
        stages[cf] = rt.stdout.strip()
        rows.append((cf, summary, t_import, t_table))
    g = git_state()
    lines = ["# external — imported sources against issue 40's targets", "",
             "Command: `nice -n 10 .venv/bin/python benchmarks/external.py --md benchmarks/results/external.md`", "",
             f"- run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {(g['commit'] or '?')[:7]}"
             f"{' (dirty)' if g['dirty'] else ''}; {os.cpu_count()} CPUs, `--cores {args.cores}`; "
             f"load average before the last run {os.getloadavg()[0]:.2f}", "",
             "| config | episodes (failed), rows | import (s) | target | whole table, fresh dir (s) | target |",
             "| --- | --- | ---: | --- | ---: | --- |"]
    for cf, s, ti, tt in rows:
        imp = "met" if ti <= TARGETS["import_s"] else "**not met**"
        tab = "met" if tt <= TARGETS["table_s"] else "**not met**"
        lines.append(f"| `{cf}` | {s['episodes']} ({s['failed']}), {s['rows']} | {ti:.1f} | ≤ 30 s: {imp} | {tt:.0f} | "
                     f"≤ 600 s: {tab} |")
    lines += ["", "The targets are issue 40's for the π0 source; π0.5 (hidden states, four more monitors) is given "
              "for scale against the same ones.", ""]
    for cf, txt in stages.items():
        lines += [f"## Stages of `{cf}` (`earlywarn runtimes`)", "", txt, ""]
    out = "\n".join(lines)
    print(out)
    if args.md:
        Path(args.md).write_text(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
