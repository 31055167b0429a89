"""Where does the mini-VLA leave the expert? It drives; the expert labels every state it visits.

    MUJOCO_GL=egl python benchmarks/policy_vs_expert.py --task 4 --reset 0 --seed 7 \
        [--checkpoint resources/minivla/policy.pt] [--shift clean] [--max-steps 520] [--every 10]

The policy acts in closed loop (real LIBERO, rendered at ``env.camera_size``, the shift applied
to its image as in the rollout stage); at every step the scripted expert (the one that made the
training data) is asked what it would do in the same state, as DAgger does. Printed: every
``--every``-th step (t, the expert's skill:phase, eef height, finger width, the policy's action,
the expert's action), then per expert phase: steps, mean |policy - expert| of the 3 translation
dims and of the 3 rotation dims, and how often the gripper commands agree. Nothing is written.
"""
from __future__ import annotations

import argparse
import collections

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", type=int, default=4)
    ap.add_argument("--reset", type=int, default=0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--shift", default="clean")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--every", type=int, default=10)
    a = ap.parse_args(argv)

    from earlywarn.config import load_config
    from earlywarn.collect.env import IMAGE_KEY, LiberoEnv
    from earlywarn.training.expert import ScriptedExpert
    from earlywarn.policies import make_policy
    from earlywarn.collect.shifts import Shift

    over = {"policy": {"minivla": {"checkpoint": a.checkpoint}}} if a.checkpoint else {}
    over["env"] = {"tasks": [a.task]}      # what the policy is checked against (its training tasks)
    cfg = load_config(overrides=over)
    policy = make_policy(cfg)
    shift = Shift(a.shift, cfg["shift"]["strength"], a.seed, a.task, cfg["shift"]["resample"])
    steps = int(a.max_steps or cfg["env"]["max_steps"])
    per_phase = collections.defaultdict(lambda: {"n": 0, "pos": 0.0, "rot": 0.0, "grip": 0})
    order: list = []
    np.set_printoptions(precision=2, suppress=True, floatmode="fixed", sign=" ")
    print(f"checkpoint {policy.describe().get('checkpoint')} sha256 {str(policy.describe().get('sha256'))[:12]} "
          f"task {a.task} reset {a.reset} seed {a.seed} shift {a.shift}")
    print("   t  expert phase          eef_z  width  policy action                                 expert action")
    success, t = False, -1
    with LiberoEnv(cfg, a.task) as env:
        obs = env.reset(a.reset, a.seed)
        ex = ScriptedExpert(env.inner, a.task)
        ex.reset(env.inner)
        policy.reset()
        for t in range(steps):
            img = shift(policy.prepare(obs[IMAGE_KEY]), a.reset, t)
            act = np.asarray(policy.act(img, env.task.instruction, policy.state_from_obs(obs)), dtype=np.float64)
            lab = ex.act(obs)
            ph = ex.phase
            if ph not in per_phase:
                order.append(ph)
            p = per_phase[ph]
            p["n"] += 1
            p["pos"] += float(np.abs(act[:3] - lab[:3]).mean())
            p["rot"] += float(np.abs(act[3:6] - lab[3:6]).mean())
            p["grip"] += int(np.sign(act[6]) == np.sign(lab[6]))
            if t % a.every == 0:
                print(f"{t:4d}  {ph:<20s} {ex.eef()[0][2]:6.3f} {ex.finger_width():6.4f}  {act}  {lab}")
            obs, _, _, _ = env.step(act)
            if env.check_success():
                success = True
                break
    print(f"\nsuccess: {success} after {t + 1} steps\n")
    print("| expert phase | steps | mean abs err xyz | mean abs err rot | gripper agrees |")
    print("|---|---|---|---|---|")
    for ph in order:
        p = per_phase[ph]
        n = max(1, p["n"])
        print(f"| {ph} | {p['n']} | {p['pos'] / n:.3f} | {p['rot'] / n:.3f} | {100 * p['grip'] / n:.0f}% |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
