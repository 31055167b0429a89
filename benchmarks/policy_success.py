"""Closed-loop success of the mini-VLA through the project's rollout stage (run_shard).

    python benchmarks/policy_success.py --tasks 4 --resets 0 20 --seed 7 \
        --shifts clean occlusion [--checkpoint resources/minivla/policy.pt] [--max-steps 520] \
        [--placement fresh] [--json episodes.json]

For every (shift, task) it runs ``earlywarn.collect.job.run_shard`` (real LIBERO, rendered, the
configured shift at ``shift.strength``, failure detectors, every-layer capture) into a scratch
directory (``--work``, default a temp dir; results/ is not touched), with action disagreement
off (it does not change the executed action, only costs time), and prints one success table.

``--placement fresh`` runs the shards as a ``placement: fresh`` collection does: ``--resets`` are
then LIBERO placement seeds (``env.seed(s); env.reset()``, no benchmark init state). ``--json``
writes one record per episode (shift, task, reset, success, steps, failure kind and onset) and
the run's conditions, so runs over disjoint resets can be merged into one table.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, nargs="+", default=None, help="default: config env.tasks")
    ap.add_argument("--resets", type=int, nargs=2, default=[0, 20])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--shifts", nargs="+", default=["clean", "occlusion"])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--work", default=None)
    ap.add_argument("--placement", choices=["benchmark", "fresh"], default="benchmark",
                    help="fresh: resets are LIBERO placement seeds (as a placement: fresh collection)")
    ap.add_argument("--json", default=None, help="write per-episode records here")
    a = ap.parse_args(argv)
    from earlywarn.config import load_config
    from earlywarn.policies import make_policy
    from earlywarn import provenance
    from earlywarn.collect.job import run_shard
    from shard_success import episode_records, shard_episodes

    over = {"disagreement": {"enabled": False}}
    if a.checkpoint:
        over["policy"] = {"minivla": {"checkpoint": a.checkpoint}}
    if a.max_steps:
        over["env"] = {"max_steps": a.max_steps}
    cfg = load_config(overrides=over)
    if a.placement == "fresh":
        cfg["env"]["placement"] = "fresh"      # what job.shard_spec sets for a fresh collection
    tasks = a.tasks if a.tasks is not None else cfg["env"]["tasks"]
    cfg["env"]["tasks"] = list(tasks)      # what the policy is checked against (its training tasks)
    policy = make_policy(cfg)
    git = provenance.git_state()           # the code that runs, read once before the first episode
    work = Path(a.work or tempfile.mkdtemp(prefix="policy_success_"))
    rows, episodes = [], []
    for shift in a.shifts:
        for task in tasks:
            t0 = time.time()
            out = work / shift / f"task{task}"
            run_shard(cfg, shift, task, a.seed, range(*a.resets), out, work / ".partial" / shift / f"task{task}",
                      policy=policy, progress=True)
            ep = shard_episodes(out)
            rows.append({"shift": shift, "task": task, "episodes": len(ep), "successes": int(ep["success"].sum()),
                         "rate": float(ep["success"].mean()), "wall_s": round(time.time() - t0, 1),
                         "failure_kinds": ep["failure_kind"].value_counts().to_dict()})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
            episodes += episode_records(ep, shift=shift, task=task)
            if a.json:
                _write_json(a, cfg, policy, git, rows, episodes)
    print(f"\nplacement {a.placement} checkpoint {policy.describe()['checkpoint']} sha256 {policy.describe()['sha256'][:12]} "
          f"seed {a.seed} resets [{a.resets[0]}, {a.resets[1]}) strength {cfg['shift']['strength']}")
    print("| shift | task | success | rate | failure kinds |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['shift']} | {r['task']} | {r['successes']}/{r['episodes']} | {100 * r['rate']:.0f}% | "
              f"{r['failure_kinds']} |")
    return 0


def _write_json(a, cfg, policy, git, rows, episodes) -> None:
    """Per-episode records and the run's conditions (rewritten after every shard)."""
    from earlywarn import __version__
    d = policy.describe()
    doc = {"command": " ".join(sys.argv), "commit": git["commit"], "dirty": git["dirty"], "earlywarn": __version__,
           "checkpoint": d.get("checkpoint"), "sha256": d.get("sha256"), "seed": a.seed,
           "resets": a.resets, "placement": a.placement, "strength": cfg["shift"]["strength"],
           "max_steps": cfg["env"]["max_steps"], "shards": rows, "episodes": episodes}
    Path(a.json).write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
