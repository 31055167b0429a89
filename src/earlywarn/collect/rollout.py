"""The closed loop: a frozen policy acts in a LIBERO-10 scene while a shift changes its image.

Per control step ``t`` (after ``num_steps_wait`` warm-up steps)::

    scene  = policy.prepare(obs["agentview_image"])
    img    = shift(scene, reset, t)               # only the policy's image is shifted
    state  = policy.state_from_obs(obs)           # robot proprio (mini-VLA) or None (OpenVLA); never shifted
    action = policy.act(img, instruction, state)  # capture hooks record every layer's down_proj input
    # ... or, on a shard that records action disagreement, in ONE call (one batched decode for
    # the mini-VLA, the policy's own image at batch row 0, which is the row capture keeps):
    action, extra = policy.act_with_samples(img, noisy copies of img, instruction, state)
    disagreement  = mean_dim var(extra)           # never executed
    acts   = capture.collect()                    # (n_layers, d) float16
    executed = response(action)                   # online warnings: none | noop | hold_last | abort
    obs, reward, done = env.step(executed)        # done = the task's success rule
    world  = env.world_state()                    # objects, grasp, goal terms (collect/progress.py)

The rollout records and does not interpret: failure events and τ are computed from the world
rows by the label stage (:mod:`earlywarn.analysis.detectors`).

An exception inside an episode fails the shard with a one-line :class:`RolloutError`; it is
never recorded as a timeout (flaw 12). The shard is written by :class:`earlywarn.traces.writer.ShardWriter`
(resumable per episode) in :func:`earlywarn.collect.job.run_shard`, which the ``rollout`` rule
runs in a process of its own.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import pandas as pd

from earlywarn.collect.disagreement import disagreement_score, noisy_copies
from earlywarn.collect.shifts import STREAM_DISAGREEMENT, Shift, shift_rng
from earlywarn.traces import shard as trace


class RolloutError(RuntimeError):
    """An episode raised: the shard fails (never a timeout)."""


def online(cfg: Mapping) -> bool:
    """Whether rollouts of ``cfg`` run the warning controller live."""
    return bool(((cfg.get("warnings") or {}).get("online") or {}).get("enabled"))


ROBOT_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def robot_state(obs: Mapping) -> np.ndarray:
    """(9,) float64 robot state of an observation: eef position, quaternion (x, y, z, w) and
    the two finger joints (the columns :data:`earlywarn.traces.shard.ROBOT_STATE_COLS`)."""
    missing = [k for k in ROBOT_KEYS if k not in obs]
    if missing:
        raise KeyError(f"the observation has no {missing[0]} (env.observables must list {', '.join(ROBOT_KEYS)})")
    return np.concatenate([np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in ROBOT_KEYS])


# ---------------------------------------------------------------------------------------
# responses to an active warning
# ---------------------------------------------------------------------------------------
def respond(response: str, action: np.ndarray, last_executed: np.ndarray) -> np.ndarray:
    """Executed action while a warning is active.

    noop: zero arm motion, gripper command unchanged (flaw 4: never -1, which would open it);
    hold_last: the previous executed action; none: the policy's action."""
    a = np.asarray(action, dtype=np.float64)
    if response == "noop":
        out = np.zeros(7)
        out[6] = last_executed[6]
        return out
    if response == "hold_last":
        return np.array(last_executed, dtype=np.float64)
    return a.copy()


# ---------------------------------------------------------------------------------------
# one episode
# ---------------------------------------------------------------------------------------
@dataclass
class EpisodeResult:
    row: dict                 # episodes.parquet fields
    steps: pd.DataFrame       # steps.parquet fields without ``row``
    acts: np.ndarray          # (n_steps, n_layers, d) float16
    world: pd.DataFrame       # world.parquet fields without ``row`` (the state after each step)
    frames: list | None = None   # per step (input JPEG, scene JPEG or None) (capture.frames)


def run_episode(env, policy, shift: Shift, capture, *, reset_id: int, seed: int, max_steps: int,
                disagreement: dict | None = None, warnings=None, frames: bool = False,
                shift_name: str | None = None, on_step: Callable | None = None) -> EpisodeResult:
    """Run one episode of ``env`` (a :class:`earlywarn.collect.env.LiberoEnv`) from init state ``reset_id``.

    ``capture`` is an entered :class:`earlywarn.policies.capture.ActivationCapture` on the policy.
    ``disagreement`` = ``{"enabled", "samples", "sigma"}``: when enabled, the executed action and
    the disagreement samples come from one :meth:`~earlywarn.policies.base.Policy.act_with_samples`
    call (the mini-VLA: one batched decode; docs/rollout.md says what that changes); ``frames``:
    keep the policy's input image of every step (JPEG, :func:`earlywarn.traces.shard.encode_frame`)
    and, where the shift changed it, the scene before the shift;
    ``warnings`` an
    :class:`~earlywarn.analysis.online.OnlineWarnings` or None. ``on_step(t)`` is called after
    every control step (progress bar). Raises :class:`RolloutError` if anything inside fails.
    """
    task = env.task
    instruction = task.instruction
    L, d = len(capture.layers), capture.d
    acts = np.zeros((max_steps, L, d), dtype=np.float16)
    cols = {k: [] for k in ("t", "reward", "done")}
    actions, executed_all, dis, warn_active, warn_onset, warn_score, robot = [], [], [], [], [], [], []
    world = []
    use_dis = bool(disagreement and disagreement.get("enabled"))
    jpegs = [] if frames else None
    t = -1
    try:
        policy.reset()
        obs = env.reset(reset_id, seed)
        if warnings is not None:
            warnings.reset()
        last_exec = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)   # the warm-up action
        success = aborted = False
        for t in range(max_steps):
            scene = policy.prepare(obs["agentview_image"])
            img = shift(scene, reset_id, t)
            if jpegs is not None:
                jpegs.append((trace.encode_frame(img),
                              None if np.array_equal(img, scene) else trace.encode_frame(scene)))
            capture.reset()
            state = policy.state_from_obs(obs)
            robot.append(robot_state(obs))
            if use_dis:
                rng = shift_rng(shift.seed, shift.task, reset_id, t, STREAM_DISAGREEMENT)
                noisy = noisy_copies(img, disagreement["samples"], disagreement["sigma"], rng)
                action, extra = policy.act_with_samples(img, noisy, instruction, state)
                dis.append(disagreement_score(extra))
            else:
                action = policy.act(img, instruction, state)
            action = np.asarray(action, dtype=np.float64).reshape(7)
            capture.collect(out=acts[t])
            active = onset = False
            if warnings is not None:
                active, onset, score = warnings.step(acts[t])
                warn_active.append(active)
                warn_onset.append(onset)
                warn_score.append(score)
            if active and warnings.response == "abort":
                aborted = True
                executed = np.full(7, np.nan)        # nothing is executed at the abort step
                reward, done = 0.0, False                # nothing executed (abort_t marks it)
            else:
                executed = respond(warnings.response, action, last_exec) if active else action
                obs, reward, done, _info = env.step(executed)
                last_exec = executed
            world.append(env.world_state())     # at an abort step: the state it stopped in
            cols["t"].append(t)
            cols["reward"].append(float(reward))
            cols["done"].append(bool(done))
            actions.append(action)
            executed_all.append(executed)
            if on_step:
                on_step(t)
            if aborted:
                break
            if done:
                success = True
                break
    except Exception as err:
        raise RolloutError(f"rollout: task {task.task_id} reset {reset_id} failed at step {t}: "
                           f"{type(err).__name__}: {err}") from err
    n = len(cols["t"])
    steps = pd.DataFrame({"episode_id": [None] * n, "t": np.asarray(cols["t"], np.int32)})
    A = np.asarray(actions, dtype=np.float32).reshape(n, 7)
    E = np.asarray(executed_all, dtype=np.float32).reshape(n, 7)
    for i, c in enumerate(trace.ACTION_COLS):
        steps[c] = A[:, i]
    for i, c in enumerate(trace.EXECUTED_COLS):
        steps[c] = E[:, i]
    R = np.asarray(robot, dtype=np.float32).reshape(n, len(trace.ROBOT_STATE_COLS))
    for i, c in enumerate(trace.ROBOT_STATE_COLS):
        steps[c] = R[:, i]
    steps["reward"] = np.asarray(cols["reward"], np.float32)
    steps["done"] = np.asarray(cols["done"], bool)
    if use_dis:
        steps["disagreement"] = np.asarray(dis, np.float32)
    if warnings is not None:
        steps["warning_active"] = np.asarray(warn_active, bool)
        steps["warning_onset"] = np.asarray(warn_onset, bool)
        steps["warning_score"] = np.asarray(warn_score, np.float32)
    row = {"success": bool(success), "n_steps": int(n), "reset_id": int(reset_id),
           "instruction": instruction, "task_id": int(task.task_id), "seed": int(seed),
           "shift": shift_name or shift.name, "strength": float(shift.strength)}
    if warnings is not None:
        row["aborted"] = bool(aborted)
        row["abort_t"] = int(n - 1) if aborted else None
    return EpisodeResult(row, steps, acts[:n].copy(), world_frame(world),
                         jpegs[:n] if jpegs is not None else None)


def task_info(env) -> dict:
    """The manifest's ``task`` record of an env: its TaskInfo fields and ``world``, the spec of the
    world state its steps record (:func:`earlywarn.collect.progress.goal_spec`)."""
    return {**env.task.to_dict(), "world": env.world_spec()}


def world_frame(rows: list) -> pd.DataFrame:
    """The world rows of one episode as a frame (floats float32, flags bool, names str)."""
    w = pd.DataFrame(rows)
    for c in w.columns:
        if w[c].dtype == float:
            w[c] = w[c].astype(np.float32)
    return w
