"""earlywarn.runtimes: per-stage wall time from Snakemake benchmark files."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from earlywarn import runtimes

HEADER = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"
T0 = 1_800_000_000.0


def _bench(logs: Path, rule: str, job: str, start: float, s: float, rss="512.5", cpu="90.0") -> None:
    f = logs / "benchmark" / rule / f"{job}.tsv"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(HEADER + f"{s}\t0:00:00\t{rss}\t1\t1\t1\t0\t0\t50\t{cpu}\n")
    os.utime(f, (T0 + start + s, T0 + start + s))


def _shard(results: Path, job: str, n: int) -> None:
    d = results / "rollouts" / job
    d.mkdir(parents=True)
    pd.DataFrame({"t": np.arange(n)}).to_parquet(d / "steps.parquet")


@pytest.fixture()
def study(tmp_path):
    logs, results = tmp_path / "logs", tmp_path / "results"
    # two rollout jobs side by side (0-100 s, 50-150 s), a live one later, two labels, a table
    _bench(logs, "rollout", "minivla/clean/task0/seed7", 0, 100)
    _bench(logs, "rollout", "minivla/occlusion/task0/seed7", 50, 100)
    _bench(logs, "label", "minivla/K5/main", 150, 10, rss="NA", cpu="NA")
    _bench(logs, "label", "minivla/K5/test", 155, 10)
    _bench(logs, "rollout_live", "minivla/occlusion/task0/seed17_noop_logistic_Ldeepest", 170, 30)
    _bench(logs, "paper", "minivla/tab_success.tex", 300, 5)
    _shard(results, "minivla/clean/task0/seed7", 400)
    _shard(results, "minivla/occlusion/task0/seed7", 600)
    _shard(results, "minivla/occlusion/task0/seed17_noop_logistic_Ldeepest", 100)
    return logs, results


def test_union_counts_overlapping_jobs_once():
    assert runtimes.union_seconds([0, 50, 200], [100, 150, 210]) == 160
    assert runtimes.union_seconds([0, 10], [100, 20]) == 100           # one inside another
    assert runtimes.union_seconds([], []) == 0


def test_stage_table_wall_job_time_and_cost_per_step(study):
    logs, results = study
    jobs = runtimes.read_benchmarks(logs)
    jobs["steps"] = runtimes.rollout_steps(jobs, results)
    t = runtimes.stage_table(jobs).set_index("stage")
    assert list(t.index) == ["rollout", "label", "rollout_live", "paper", "total"]   # DAG order
    assert t.loc["rollout", "wall_s"] == pytest.approx(150)      # side by side: once
    assert t.loc["rollout", "job_s"] == pytest.approx(200)
    assert t.loc["rollout", "steps"] == 1000
    assert t.loc["rollout", "s_per_step"] == pytest.approx(0.2)
    assert t.loc["rollout_live", "s_per_step"] == pytest.approx(0.3)
    assert t.loc["label", "wall_s"] == pytest.approx(15)
    assert np.isnan(t.loc["label", "steps"]) and t.loc["label", "cpu_s"] == 90   # NA sample skipped
    assert t.loc["total", "wall_s"] == pytest.approx(150 + 15 + 30 + 5)
    assert t.loc["total", "end"] - t.loc["total", "start"] == pytest.approx(305)
    assert t.loc["total", "s_per_step"] == pytest.approx(230 / 1100)
    md = runtimes.to_markdown(runtimes.stage_table(jobs))
    assert "| rollout | 2 | 0:02:30 | 0:03:20 |" in md and "span 0:05:05" in md
    bare = runtimes.stage_table(jobs.drop(columns="steps")).set_index("stage")   # steps not read
    assert bare["steps"].isna().all() and bare["s_per_step"].isna().all()
    assert bare.loc["rollout", "wall_s"] == pytest.approx(150)


def test_cli_prints_and_writes_the_table(study, tmp_path):
    logs, results = study
    out = tmp_path / "runtimes.md"
    res = subprocess.run([sys.executable, "-m", "earlywarn.cli", "runtimes", "--logs", str(logs),
                          "--results", str(results), "--md", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert out.read_text() == res.stdout and "| **total** | 6 |" in res.stdout


@pytest.mark.parametrize("case", ["no_dir", "bad_tsv", "outside_rule"])
def test_bad_benchmarks_are_one_line_errors_naming_the_file(tmp_path, case):
    logs = tmp_path / "logs"
    if case == "bad_tsv":
        f = logs / "benchmark" / "fit" / "minivla" / "K5" / "heldout.tsv"
        f.parent.mkdir(parents=True)
        f.write_text("wall\n")
        want = str(f)
    elif case == "outside_rule":
        f = logs / "benchmark" / "stray.tsv"
        f.parent.mkdir(parents=True)
        f.write_text(HEADER + "1\t0\t1\t1\t1\t1\t0\t0\t1\t1\n")
        want = str(f)
    else:
        want = str(logs / "benchmark")
    res = subprocess.run([sys.executable, "-m", "earlywarn.cli", "runtimes", "--logs", str(logs)],
                         capture_output=True, text=True)
    assert res.returncode == 1 and res.stdout == ""
    assert len(res.stderr.strip().splitlines()) == 1 and want in res.stderr, res.stderr
