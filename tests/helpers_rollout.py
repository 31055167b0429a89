"""Shared helpers of the rollout tests and benchmarks/rollout.py.

- :func:`tiny_policy`: a small real mini-VLA (untrained, seeded; Llama decoder at
  ``language_model.model.layers``), optionally saved as a checkpoint for the minivla backend;
- :func:`tiny_config`: a validated config for 1 task, few resets, short episodes;
- :class:`Scripted`: OSC_POSE delta actions toward privileged positions (scripted motions
  that provoke detector events in real LIBERO scenes).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]

TINY_ARCH = dict(image_size=64, enc_channels=(8, 16, 16, 32), hidden=64, intermediate=96, layers=3,
                 heads=4, max_positions=128)


def tiny_policy(seed: int = 0, path: str | Path | None = None, **arch):
    """A real, randomly initialised small MiniVLA; saved to ``path`` (and reloaded) if given."""
    from earlywarn.policies.minivla.policy import MiniVLA, MiniVLAConfig
    pol = MiniVLA.build_untrained(seed=seed, cfg=MiniVLAConfig(**{**TINY_ARCH, **arch}))
    if path is not None:
        pol.save(path)
        pol = MiniVLA.load(path)
    return pol


def tiny_config(checkpoint: str | Path = "resources/minivla/policy.pt", tasks=(0,), resets=(0, 2),
                max_steps: int = 12, seed: int = 7, over: dict | None = None) -> dict:
    """Validated config: 1 task, resets [0, 2), 64 px camera, 2 warm-up steps, short episodes."""
    from earlywarn.config import deep_merge, load_config
    from earlywarn.registries import names
    cfg = {
        "policy": {"backend": "minivla", "minivla": {"checkpoint": str(checkpoint)}},
        "env": {"tasks": list(tasks), "camera_size": 64, "max_steps": max_steps, "num_steps_wait": 2},
        "collections": {"main": {"seed": seed, "resets": list(resets), "shifts": ["clean", "occlusion"]}},
        "protocols": {"matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"}},
        "evaluate": {"transfer_shifts": ["occlusion"]},
        "disagreement": {"enabled": True, "samples": 2, "sigma": 5.1},
    }
    return load_config(deep_merge(cfg, over or {}), names=names())     # as the workflow validates


class Scripted:
    """Scripted OSC_POSE motions on a :class:`earlywarn.collect.env.LiberoEnv` (privileged state).

    ``goto(p)`` steps toward ``p`` with delta actions ``clip((p - eef) / 0.05 * gain, -1, 1)``
    (0.05 m per unit action), keeping the gripper command; every step is recorded in
    ``self.trace`` and passed to ``on_step(t)`` (the detector under test).
    """

    def __init__(self, env, on_step=None, gripper: float = -1.0):
        self.env, self.on_step, self.gripper = env, on_step, gripper
        self.t = 0

    def step(self, action):
        obs, reward, done, info = self.env.step(action)
        if self.on_step is not None:
            self.on_step(self.t)
        self.t += 1
        return obs

    def goto(self, p, tol: float = 0.01, max_steps: int = 60, gain: float = 1.5):
        p = np.asarray(p, dtype=np.float64)
        for _ in range(max_steps):
            err = p - self.env.eef_pos()
            if np.linalg.norm(err) < tol:
                return True
            a = np.zeros(7)
            a[:3] = np.clip(err / 0.05 * gain, -1, 1)
            a[6] = self.gripper
            self.step(a)
        return False

    def hold(self, n: int, gripper: float | None = None):
        if gripper is not None:
            self.gripper = gripper
        for _ in range(n):
            a = np.zeros(7)
            a[6] = self.gripper
            self.step(a)

    def grasp(self, obj: str, z_offset: float = 0.0, lift: float = 0.15):
        """Open, go above ``obj``, descend, close, lift by ``lift``."""
        pos = self.env.object_positions()[obj]
        self.gripper = -1.0
        self.goto(pos + [0, 0, 0.12])
        pos = self.env.object_positions()[obj]
        self.goto(pos + [0, 0, z_offset], tol=0.008)
        self.hold(12, gripper=1.0)
        here = self.env.eef_pos()
        self.goto(here + [0, 0, lift])


def expert_run(env, reset_id: int, seed: int = 7, release_above: float = 0.0, max_steps: int = 360,
               on_step=None, until=None):
    """The scripted expert of ``env``'s task from init state ``reset_id`` (physics only), with
    every placement released ``release_above`` m higher than the expert's own (0: as it places;
    0.10: each object is let go 10 cm above its destination and falls onto it). ``on_step(t)``
    after every step; ``until(expert) -> bool`` stops early. Returns the expert."""
    import copy

    from earlywarn.training.expert import ScriptedExpert

    obs = env.reset(reset_id, seed)
    ex = ScriptedExpert(env.inner, env.task.task_id)
    plan = []
    for skill in ex.plan:
        skill = copy.copy(skill)
        if release_above and getattr(skill, "place_z", None) is not None:
            skill.place_z += release_above
            skill.carry_z = max(skill.carry_z, skill.place_z + 0.05)
        plan.append(skill)
    ex.plan = plan
    for t in range(max_steps):
        obs, _, done, _ = env.step(ex.act(obs))
        if on_step is not None:
            on_step(t)
        if done or (until is not None and until(ex)):
            break
    return ex
