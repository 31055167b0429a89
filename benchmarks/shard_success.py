"""Closed-loop success tables from rollout shards the rollout rule wrote.

    python benchmarks/shard_success.py results/rollouts/minivla [--json success.json]

Reads every ``<shift>/task<t>/seed<s>/`` shard under the directory (``episodes.parquet`` and
``manifest.json``), groups the shards by (scenes, shift), where scenes is the collection's kind
(benchmark init states, or fresh placements when the shard's config has ``env.placement:
fresh``), and prints per task and on average: successes, rate, and the change against the
clean shards of the same scenes and seed. The checkpoint sha256, commit and wall time of every
shard come from its manifest, so a table is traceable to the runs behind it. ``--json`` writes
the per-episode outcomes (reset, success, steps, failure kind, its onset and confirmation, as the
label stage's detectors find them from the shard's world state with their default thresholds)
beside the table.
Live online-response shards (``seed<s>_<response>_...``) are skipped.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def shard_episodes(shard):
    """A shard's episodes with the failure the detectors find (default thresholds, τ = onset)."""
    from earlywarn.analysis.detectors import DetectorParams, failure_times
    from earlywarn.traces.traceset import TraceSet

    return failure_times(TraceSet([shard]), DetectorParams(), "onset")


def read_shards(root: Path) -> list[dict]:
    """One record per shard directory under ``root``: manifest facts + its episodes frame (with
    the detectors' failures)."""
    out = []
    for man in sorted(root.glob("*/task*/seed*/manifest.json")):
        shard = man.parent
        if not shard.name[len("seed"):].isdigit():
            continue                                  # an online-response shard
        m = json.loads(man.read_text())
        ep = shard_episodes(shard)
        cfg = m.get("config") or {}
        scenes = "fresh" if (cfg.get("env") or {}).get("placement") == "fresh" else "benchmark"
        out.append({"dir": str(shard), "shift": m["shift"]["shift"], "task": int(m["task"]["task_id"]),
                    "seed": int(m["seed"]), "scenes": scenes, "resets": list(m["resets"]),
                    "sha256": m["checkpoint_sha256"], "commit": (m.get("git") or {}).get("commit"),
                    "wall_s": float(m["wall_s"]), "episodes": ep})
    if not out:
        raise SystemExit(f"shard_success: no rollout shard (*/task*/seed*/manifest.json) under {root}")
    return out


def episode_records(ep, **keys) -> list[dict]:
    """Per-episode outcomes of a :func:`shard_episodes` frame, each record led by ``keys``."""
    import pandas as pd

    def opt(x):
        return None if pd.isna(x) else int(x)
    return [{**keys, "reset": int(e.reset_id), "success": bool(e.success), "n_steps": int(e.n_steps),
             "failure_kind": e.failure_kind, "failure_t": opt(e.tau_onset), "tau_confirm": opt(e.tau_confirm)}
            for e in ep.itertuples()]


def _span(resets: list[int]) -> str:
    lo, hi = min(resets), max(resets)
    return f"{lo}-{hi}" if sorted(resets) == list(range(lo, hi + 1)) else ",".join(map(str, resets))


def table(shards: list[dict]) -> str:
    """Markdown: one row per (scenes, seed, shift), one column per task, and the average."""
    tasks = sorted({s["task"] for s in shards})
    groups: dict = {}
    for s in shards:
        groups.setdefault((s["scenes"], s["seed"], s["shift"]), {})[s["task"]] = s
    order = ["clean", "occlusion", "jitter", "color"]
    keys = sorted(groups, key=lambda k: (k[0] != "benchmark", k[1], order.index(k[2]) if k[2] in order else 9, k[2]))
    head = "| scenes | seed | shift | " + " | ".join(f"task {t}" for t in tasks) + " | average | vs clean |"
    lines = [head, "|" + "---|" * (len(tasks) + 5)]
    for key in keys:
        g = groups[key]
        cells, rates = [], []
        for t in tasks:
            if t in g:
                ep = g[t]["episodes"]
                cells.append(f"{int(ep['success'].sum())}/{len(ep)}")
                rates.append(float(ep["success"].mean()))
            else:
                cells.append("—")
        avg = sum(rates) / len(rates) if rates else float("nan")
        clean = groups.get((key[0], key[1], "clean"), {})
        same = [t for t in tasks if t in g and t in clean]
        if key[2] != "clean" and same and len(same) == len(rates):
            c = sum(float(clean[t]["episodes"]["success"].mean()) for t in same) / len(same)
            delta = f"{100 * (avg - c):+.0f} points"
        else:
            delta = "—"
        resets = sorted({r for s in g.values() for r in s["resets"]})
        lines.append(f"| {key[0]} {_span(resets)} | {key[1]} | {key[2]} | " + " | ".join(cells)
                     + f" | {100 * avg:.0f}% | {delta} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="a policy's rollout directory, e.g. results/rollouts/minivla")
    ap.add_argument("--json", default=None, help="write per-episode outcomes here")
    a = ap.parse_args(argv)
    shards = read_shards(Path(a.root))
    shas = sorted({s["sha256"] for s in shards})
    commits = sorted({str(s["commit"]) for s in shards})
    print(f"{len(shards)} shards, {sum(len(s['episodes']) for s in shards)} episodes; checkpoint sha256 "
          f"{', '.join(x[:12] for x in shas)}; commits {', '.join(c[:7] for c in commits)}; "
          f"rollout wall Σ {sum(s['wall_s'] for s in shards) / 60:.1f} min\n")
    print(table(shards))
    if a.json:
        rows = [r for s in shards for r in episode_records(s["episodes"], scenes=s["scenes"], seed=s["seed"],
                                                              shift=s["shift"], task=s["task"])]
        doc = {"shards": [{k: v for k, v in s.items() if k != "episodes"} for s in shards], "episodes": rows}
        Path(a.json).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"\nper-episode outcomes: {a.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
