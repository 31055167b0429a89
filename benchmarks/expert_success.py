"""Success table of the scripted expert (src/earlywarn/expert.py), physics only (no rendering).

    python benchmarks/expert_success.py --tasks 0 1 2 3 4 --inits 0 50 [--out FILE.json]

Runs one expert episode per (task, init state) with the rollout settings of config.yaml
(max_steps 520, 10 wait steps, seed 0, no action noise) and prints one row per task:
successes / episodes and the phases where failed episodes ended.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--inits", type=int, nargs=2, default=[0, 50], metavar=("START", "STOP"))
    ap.add_argument("--max-steps", type=int, default=520)
    ap.add_argument("--out", default=None, help="also write the per-episode results as JSON")
    a = ap.parse_args(argv)
    from earlywarn.training.expert import make_physics_env, run_expert_episode

    rows, per_ep = [], []
    for task in a.tasks:
        env, inits, _ = make_physics_env(task)
        t0 = time.time()
        ok, fails = 0, collections.Counter()
        for i in range(*a.inits):
            r = run_expert_episode(env, inits[i], task, max_steps=a.max_steps)
            ok += r["success"]
            if not r["success"]:
                fails[r["phase"]] += 1
            per_ep.append({"task": task, "init": i, **r})
            print(f"task {task} init {i}: {'ok  ' if r['success'] else 'FAIL'} steps {r['steps']} "
                  f"phase {r['phase']}", file=sys.stderr, flush=True)
        n = a.inits[1] - a.inits[0]
        rows.append((task, ok, n, time.time() - t0, dict(fails)))
        env.close()
    print(f"\n| task | success | rate | wall s | failed episodes ended in |\n|---|---|---|---|---|")
    for task, ok, n, wall, fails in rows:
        print(f"| {task} | {ok}/{n} | {100.0 * ok / n:.0f}% | {wall:.0f} | {fails or '-'} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"inits": a.inits, "max_steps": a.max_steps, "episodes": per_ep}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
