"""Rollout overhead: ms per control step of the bare simulator vs the full closed loop, one run.

    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/rollout.py [--steps 40] [--rounds 3]

* **bare**: ``env.step(action)`` with the 128 px agentview render (what any LIBERO evaluation
  pays), replaying the executed actions of the full loop from the same init state;
* **full**: the rollout loop of ``earlywarn.collect.rollout.run_episode``: policy ``prepare`` + occlusion
  shift + ``act`` with every decoder layer's ``mlp.down_proj`` input captured (fp16) + env step
  and render + failure detectors + per-step records, plus the writer's per-episode save
  (``ShardWriter.add_episode``) spread over the episode's steps.

Per-step time is measured between consecutive steps (resets excluded), median over ``--rounds``
alternating bare/full episodes so that load from other processes hits both alike. Policies: the
small test policy of the rollout tests (``tests/helpers_rollout.tiny_policy``, the acceptance
target: full ≤ 1.5× bare), the default study's committed checkpoint
(``resources/minivla/policy.pt``) when it exists, and the largest mini-VLA architecture
(``MiniVLAConfig()`` defaults, untrained weights); ``--disagreement`` adds a row with the 3
extra policy calls per step of the committed policy (batched ``act_batch``).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from helpers_rollout import tiny_config, tiny_policy  # noqa: E402


def _bare(env, actions, reset_id, seed):
    env.reset(reset_id, seed)
    stamps = []
    for a in actions:
        env.step(a)
        stamps.append(time.perf_counter())
    return float(np.median(np.diff(stamps))) * 1e3


def _full(env, policy, shift, writer, max_steps, reset_id, seed, disagreement):
    from earlywarn.policies.capture import ActivationCapture
    from earlywarn.collect.rollout import run_episode
    stamps = []
    with ActivationCapture(policy.decoder_layers(), "all") as cap:
        res = run_episode(env, policy, shift, cap, reset_id=reset_id, seed=seed, max_steps=max_steps,
                          disagreement=disagreement, on_step=lambda t: stamps.append(time.perf_counter()))
    t0 = time.perf_counter()
    res.steps["episode_id"] = "bench"
    writer.add_episode(reset_id, res.row, res.steps, res.acts)
    t_write = (time.perf_counter() - t0) * 1e3
    per_step = float(np.median(np.diff(stamps))) * 1e3 + t_write / len(stamps)
    executed = res.steps[[f"executed_{i}" for i in range(7)]].to_numpy(np.float64)
    return per_step, executed, t_write / len(stamps), cap.layers


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--size", type=int, default=128, help="agentview side (px)")
    ap.add_argument("--disagreement", action="store_true", help="also time 3 extra policy calls/step")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    from earlywarn.collect.env import LiberoEnv
    from earlywarn.policies.minivla.policy import MiniVLA
    from earlywarn.collect.shifts import Shift
    from earlywarn.traces.writer import ShardWriter

    cfg = tiny_config(max_steps=a.steps)
    from earlywarn.config import REPO_ROOT

    policies = {"tiny test policy": tiny_policy(0)}
    committed = REPO_ROOT / "resources" / "minivla" / "policy.pt"
    main_name = "mini-VLA (committed)" if committed.exists() else "mini-VLA 6x512 (untrained)"
    if committed.exists():
        policies[main_name] = MiniVLA.load(committed)
    policies["mini-VLA 6x512 (untrained)"] = MiniVLA.build_untrained(0)
    variants = [(name, pol, None) for name, pol in policies.items()]
    if a.disagreement:
        variants.append((f"{main_name} + disagreement(3)", policies[main_name],
                         {"enabled": True, "samples": 3, "sigma": 5.1}))
    shift = Shift("occlusion", 0.35, seed=7, task=0)
    rows = []
    with LiberoEnv(cfg, 0, camera_size=a.size) as env, tempfile.TemporaryDirectory() as tmp:
        for name, pol, dis in variants:
            writer = ShardWriter(Path(tmp) / name / "out", Path(tmp) / name / "partial", {}, 
                                 list(range(pol.n_layers)), log=lambda m: None)
            bare, full, wr = [], [], []
            for r in range(a.rounds):
                f, executed, w, layers = _full(env, pol, shift, writer, a.steps, r, 7, dis)
                bare.append(_bare(env, executed, r, 7))
                full.append(f)
                wr.append(w)
            rows.append((name, pol.n_layers, pol.mlp_dim, float(np.median(bare)), float(np.median(full)),
                         float(np.median(wr))))
    print(f"rollout benchmark: LIBERO-10 task 0, {a.size}px agentview, {a.steps} steps x {a.rounds} "
          f"rounds, torch threads 1, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    print(f"{'policy':38s} {'layers x d':>10s} {'bare ms/step':>13s} {'full ms/step':>13s} "
          f"{'(writer)':>9s} {'ratio':>6s}")
    for name, L, d, b, f, w in rows:
        print(f"{name:38s} {f'{L} x {d}':>10s} {b:13.1f} {f:13.1f} {w:9.2f} {f / b:6.2f}x")
    goal = rows[0][4] / rows[0][3]
    print(f"goal (tiny test policy): full <= 1.5x bare: {'met' if goal <= 1.5 else 'NOT met'} ({goal:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
