"""Success table of the scripted expert (src/earlywarn/training/expert.py), physics only (no rendering).

    python benchmarks/expert_success.py --tasks 0 1 2 3 4 --inits 0 50 [--out FILE.json]
    python benchmarks/expert_success.py --tasks 0 1 2 3 4 --fresh 1000 1020 [--out FILE.json]

``--inits START STOP``: one episode per benchmark init state (``env.seed(0); env.reset();
set_init_state(init[i])``). ``--fresh START STOP``: one episode per seed s, on a fresh
placement drawn by LIBERO's own sampler (``env.seed(s); env.reset()``, no init state), the way
new demonstrations are recorded. Both use the rollout settings of config.yaml (max_steps 520,
10 wait steps); ``--noise`` adds the demos' Gaussian noise to the executed arm dims (default
none; its generator is seeded by the init state / the seed). One env per task serves all its
episodes: LIBERO re-places the fixtures (cabinet, wine rack) at every reset in a way
``env.seed`` does not fix (it depends on how many resets came before in the process), so an
episode's result is reproduced by rerunning the same command, not by running it alone.
Prints one line per episode (stderr) and one row per task: successes / episodes and where the
failed episodes ended (the expert's skill:phase at the last step, and how many of the task's
BDDL goal predicates then held).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--inits", type=int, nargs=2, metavar=("START", "STOP"),
                      help="benchmark init states START..STOP-1 (default 0 50)")
    mode.add_argument("--fresh", type=int, nargs=2, metavar=("SEED_START", "SEED_STOP"),
                      help="fresh placements from LIBERO's sampler, env seeds SEED_START..SEED_STOP-1")
    ap.add_argument("--max-steps", type=int, default=520)
    ap.add_argument("--noise", type=float, default=0.0,
                    help="std of Gaussian noise on the executed arm dims, as the demos add (default 0)")
    ap.add_argument("--out", default=None, help="also write the per-episode results as JSON")
    a = ap.parse_args(argv)
    if a.fresh is None and a.inits is None:
        a.inits = [0, 50]
    from earlywarn.training.expert import make_physics_env, run_expert_episode

    rng_ = range(*(a.fresh or a.inits))
    label = f"fresh seeds {rng_.start}-{rng_.stop - 1}" if a.fresh else f"init states {rng_.start}-{rng_.stop - 1}"
    rows, per_ep = [], []
    for task in a.tasks:
        env, inits, _ = make_physics_env(task)
        if a.inits and not 0 <= a.inits[0] < a.inits[1] <= len(inits):
            raise SystemExit(f"expert_success: --inits {a.inits[0]} {a.inits[1]} outside task {task}'s "
                             f"{len(inits)} init states")
        t0 = time.time()
        ok, fails = 0, collections.Counter()
        for i in rng_:
            if a.fresh:
                r = run_expert_episode(env, None, task, max_steps=a.max_steps, seed=i, noise=a.noise)
            else:
                r = run_expert_episode(env, inits[i], task, max_steps=a.max_steps, noise=a.noise,
                                       rng=np.random.default_rng(i))
            ok += r["success"]
            held = sum(r["goals"].values())
            if not r["success"]:
                fails[f"{r['phase']} ({held}/{len(r['goals'])} goals)"] += 1
            per_ep.append({"task": task, ("seed" if a.fresh else "init"): i, **r})
            print(f"task {task} {'seed' if a.fresh else 'init'} {i}: {'ok  ' if r['success'] else 'FAIL'} "
                  f"steps {r['steps']} phase {r['phase']} goals {r['goals']}", file=sys.stderr, flush=True)
        rows.append((task, ok, len(rng_), time.time() - t0, fails))
        env.close()
    print(f"\n{label}, max_steps {a.max_steps}, noise {a.noise}\n")
    print("| task | success | rate | wall s | failed episodes ended in (expert phase, goal predicates holding) |")
    print("|---|---|---|---|---|")
    for task, ok, n, wall, fails in rows:
        ends = ", ".join(f"{k}: {v}" for k, v in fails.most_common()) or "-"
        print(f"| {task} | {ok}/{n} | {100.0 * ok / n:.0f}% | {wall:.0f} | {ends} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"mode": "fresh" if a.fresh else "inits", "range": [rng_.start, rng_.stop],
                       "max_steps": a.max_steps, "noise": a.noise, "episodes": per_ep}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
