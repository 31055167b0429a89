"""Where a study's time went: wall time per stage from the rules' Snakemake benchmark files.

Every rule of the DAG declares ``benchmark: logs/benchmark/<rule>/<job>.tsv``; Snakemake writes
that file when the job ends, with the job's wall seconds (``s``), CPU seconds (``cpu_time``) and
peak memory (``max_rss``, MB) of the job's process tree. So ``[mtime - s, mtime]`` is the interval
the job ran in, and

- a stage's **wall time** is the length of the union of its jobs' intervals (two jobs that ran side
  by side count once), its **job time** the sum of their durations;
- the study's wall time is the union over every job, and its span first start → last end;
- a rollout job's steps are the rows of its shard's ``steps.parquet``
  (``results/rollouts/<job>/``, the same relative path), which gives the cost per step: the job's
  seconds (environment builds and resets included) over its steps.

A job that was interrupted and rerun counts with its last, finished attempt only; a job that
Snakemake did not need to run (its output was up to date) has its file from the run that built
it, so read the table of a study run from a clean ``results/`` and ``logs/``.

    earlywarn runtimes [--logs logs] [--results results] [--md FILE]
"""
from __future__ import annotations

import datetime as _dt
from pathlib import Path

import pandas as pd

from earlywarn import pipeline

#: the DAG's stages in the order a study runs them (others follow, sorted)
STAGE_ORDER = pipeline.STAGE_ORDER
#: rules whose jobs write one trace shard each, at ``results/rollouts/<job>``
ROLLOUT_RULES = pipeline.ROLLOUT_STAGES


class BenchmarkError(ValueError):
    """A benchmark directory or file that cannot be read (the message names it)."""


def read_benchmarks(logs: str | Path) -> pd.DataFrame:
    """One row per job benchmark file under ``<logs>/benchmark``.

    Returns
    -------
    DataFrame with columns ``rule`` (str), ``job`` (str, the path below the rule's folder without
    ``.tsv``), ``s`` (wall seconds), ``cpu_s`` (CPU seconds, NaN where Snakemake had no sample),
    ``max_rss_mb`` (float, NaN likewise), ``end`` (the file's mtime, POSIX seconds) and
    ``start`` (``end - s``), sorted by ``start``.
    """
    root = Path(logs) / "benchmark"
    if not root.is_dir():
        raise BenchmarkError(f"runtimes: no benchmark files: {root} is not a directory (run the study first)")
    rows = []
    for f in sorted(root.rglob("*.tsv")):
        rel = f.relative_to(root)
        if len(rel.parts) < 2:
            raise BenchmarkError(f"runtimes: {f}: not in a rule's folder (<logs>/benchmark/<rule>/<job>.tsv)")
        try:
            t = pd.read_csv(f, sep="\t", na_values=["NA", "-"])
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
            raise BenchmarkError(f"runtimes: {f}: not a Snakemake benchmark TSV ({err})") from None
        if "s" not in t.columns or t.empty:
            raise BenchmarkError(f"runtimes: {f}: not a Snakemake benchmark TSV (no 's' column or no row)")
        last = t.iloc[-1]                        # benchmark repeats: the last one (the study runs 1)
        s = float(last["s"])
        end = f.stat().st_mtime
        rows.append({"rule": rel.parts[0], "job": str(Path(*rel.parts[1:]).with_suffix("")), "s": s,
                     "cpu_s": float(last["cpu_time"]) if "cpu_time" in t.columns else float("nan"),
                     "max_rss_mb": float(last["max_rss"]) if "max_rss" in t.columns else float("nan"),
                     "end": end, "start": end - s})
    if not rows:
        raise BenchmarkError(f"runtimes: no benchmark files under {root}")
    return pd.DataFrame(rows).sort_values(["start", "rule", "job"], ignore_index=True)


def union_seconds(starts, ends) -> float:
    """Length of the union of the intervals ``[starts[i], ends[i]]`` (seconds)."""
    total, cur_a, cur_b = 0.0, None, None
    for a, b in sorted(zip(starts, ends)):
        if cur_b is None or a > cur_b:
            if cur_b is not None:
                total += cur_b - cur_a
            cur_a, cur_b = a, b
        else:
            cur_b = max(cur_b, b)
    if cur_b is not None:
        total += cur_b - cur_a
    return float(total)


def rollout_steps(jobs: pd.DataFrame, results: str | Path) -> pd.Series:
    """Steps of each rollout job's shard (NaN for other rules, or a shard that is not there).

    ``results/rollouts/<job>/steps.parquet``'s row count, from its footer (no data read).
    """
    import pyarrow.parquet as pq

    out = []
    for r in jobs.itertuples():
        p = Path(results) / "rollouts" / r.job / "steps.parquet"
        out.append(float(pq.ParquetFile(p).metadata.num_rows) if r.rule in ROLLOUT_RULES and p.exists()
                   else float("nan"))
    return pd.Series(out, index=jobs.index, name="steps")


def stage_table(jobs: pd.DataFrame) -> pd.DataFrame:
    """One row per stage (rule), in :data:`STAGE_ORDER`, plus a ``total`` row.

    Columns: ``stage``, ``jobs``, ``wall_s`` (union of the jobs' intervals), ``job_s`` (sum of
    durations), ``cpu_s``, ``max_rss_mb`` (largest of any job), ``steps`` (the steps of the jobs
    with a shard, :func:`rollout_steps`; NaN without any), ``s_per_step`` (those jobs' seconds
    over their steps), ``start``/``end`` (POSIX seconds).
    """
    jobs = jobs.assign(steps=jobs.get("steps", float("nan")))      # a table without steps: no job has a shard
    rules = set(jobs["rule"])
    order = [r for r in STAGE_ORDER if r in rules] + sorted(rules - set(STAGE_ORDER))

    def row(name, g):
        sharded = g[g["steps"].notna()]
        steps = float(sharded["steps"].sum())
        return {"stage": name, "jobs": len(g), "wall_s": union_seconds(g["start"], g["end"]),
                "job_s": float(g["s"].sum()), "cpu_s": float(g["cpu_s"].sum(min_count=1)),
                "max_rss_mb": float(g["max_rss_mb"].max()),
                "steps": steps if len(sharded) else float("nan"),
                "s_per_step": float(sharded["s"].sum()) / steps if steps > 0 else float("nan"),
                "start": float(g["start"].min()), "end": float(g["end"].max())}

    rows = [row(r, jobs[jobs["rule"] == r]) for r in order]
    rows.append(row("total", jobs))
    return pd.DataFrame(rows)


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _num(x: float, fmt: str) -> str:
    return "" if x != x else format(x, fmt)


def to_markdown(table: pd.DataFrame) -> str:
    """The stage table as Markdown, with the study's span (first start → last end, UTC)."""
    tot = table[table["stage"] == "total"].iloc[0]
    utc = _dt.timezone.utc
    t0 = _dt.datetime.fromtimestamp(tot["start"], utc).strftime("%Y-%m-%d %H:%M:%S")
    t1 = _dt.datetime.fromtimestamp(tot["end"], utc).strftime("%Y-%m-%d %H:%M:%S")
    lines = [f"Jobs ran {t0} → {t1} UTC (span {_hms(tot['end'] - tot['start'])}; "
             f"some job running for {_hms(tot['wall_s'])} of it).", "",
             "| stage | jobs | wall (union of its jobs) | job time (sum) | CPU time | max RSS (MB) | steps | s per step |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in table.itertuples():
        name = f"**{r.stage}**" if r.stage == "total" else r.stage
        lines.append(f"| {name} | {r.jobs} | {_hms(r.wall_s)} | {_hms(r.job_s)} | "
                     f"{'' if r.cpu_s != r.cpu_s else _hms(r.cpu_s)} | {_num(r.max_rss_mb, '.0f')} | "
                     f"{_num(r.steps, '.0f')} | {_num(r.s_per_step, '.3f')} |")
    return "\n".join(lines) + "\n"


def main(logs: str | Path = "logs", results: str | Path = "results", md: str | Path | None = None) -> int:
    """``earlywarn runtimes``: print (and optionally write) the stage table of a study run."""
    jobs = read_benchmarks(logs)
    jobs["steps"] = rollout_steps(jobs, results)
    text = to_markdown(stage_table(jobs))
    if md:
        Path(md).write_text(text)
    print(text, end="")
    return 0
