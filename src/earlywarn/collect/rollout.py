"""The closed loop: a frozen policy acts in a LIBERO-10 scene while a shift changes its image.

Per control step ``t`` (after ``num_steps_wait`` warm-up steps)::

    img    = shift(policy.prepare(obs["agentview_image"]), reset, t)   # only the policy's image
    state  = policy.state_from_obs(obs)           # robot proprio (mini-VLA) or None (OpenVLA); never shifted
    action = policy.act(img, instruction, state)  # capture hooks record every layer's down_proj input
    # ... or, on a shard that records action disagreement, in ONE call (one batched decode for
    # the mini-VLA, the policy's own image at batch row 0, which is the row capture keeps):
    action, extra = policy.act_with_samples(img, noisy copies of img, instruction, state)
    disagreement  = mean_dim var(extra)           # never executed
    acts   = capture.collect()                    # (n_layers, d) float16
    executed = response(action)                   # online warnings: none | noop | hold_last | abort
    obs, reward, done = env.step(executed)        # done = the task's success rule
    detector.update(t, world state)               # wrong_object | drop | goal_drift events

An exception inside an episode fails the shard with a one-line :class:`RolloutError`; it is
never recorded as a timeout (flaw 12). The shard is written by :class:`earlywarn.traces.writer.ShardWriter`
(resumable per episode). Entry point: :func:`run_shard`, which the ``rollout`` rule runs in a
process of its own through :mod:`earlywarn.collect.job`.
"""
from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import pandas as pd

from earlywarn.collect.detectors import EventDetector, failure_time, read_state, target_predicates
from earlywarn.collect.disagreement import disagreement_score, noisy_copies
from earlywarn.collect.shifts import STREAM_DISAGREEMENT, Shift, shift_rng
from earlywarn.traces import shard as trace

#: config sections that reach a shard (plus the warning controller's keys when it runs online)
CONFIG_KEYS = ("env", "shift", "capture", "disagreement", "policy")
ONLINE_KEYS = ("warnings.online", "warnings.consecutive", "warnings.active_steps", "warnings.cooldown")
#: modules that never change a shard's data files (bookkeeping: validation, provenance records)
BOOKKEEPING = ("earlywarn.config", "earlywarn.provenance")

log = logging.getLogger("earlywarn.collect.rollout")


class RolloutError(RuntimeError):
    """An episode raised: the shard fails (never a timeout)."""


# ---------------------------------------------------------------------------------------
# what determines a shard: config subset and code
# ---------------------------------------------------------------------------------------
def online(cfg: Mapping) -> bool:
    """Whether rollouts of ``cfg`` run the warning controller live."""
    return bool(((cfg.get("warnings") or {}).get("online") or {}).get("enabled"))


def disagreement_shifts(cfg: Mapping, collection: str) -> list[str]:
    """Shifts of ``collection`` whose shards compute action disagreement.

    ``collections.<name>.disagreement``: ``auto`` (default) = ``fit.shift`` when some protocol
    evaluates on the collection (the tables read disagreement only there: the layer table, the
    layer figure and the K sweep, all on failed ``fit.shift`` episodes of an evaluate
    partition), else none; or an explicit list, each a shift the collection records (a
    one-line :class:`~earlywarn.config.ConfigError` otherwise). Empty when
    ``disagreement.enabled`` is false."""
    from earlywarn.config import ConfigError

    col = cfg["collections"][collection]
    if not (cfg.get("disagreement") or {}).get("enabled", False):
        return []
    want = col.get("disagreement", "auto")
    if want == "auto":
        evaluated = any(spec["evaluate"] == collection for spec in (cfg.get("protocols") or {}).values())
        fit = (cfg.get("fit") or {}).get("shift")
        return [fit] if evaluated and fit in col["shifts"] else []
    bad = [s for s in want if s not in col["shifts"]]
    if bad:
        raise ConfigError(f"config: collections.{collection}.disagreement has {bad[0]!r}, which the "
                          f"collection does not record (allowed values: auto, or some of {', '.join(col['shifts'])})")
    return [s for s in col["shifts"] if s in want]


def shard_config(cfg: Mapping, shift: str | None = None, seed: int | None = None) -> dict:
    """The config subset that determines a shard's content: :data:`CONFIG_KEYS`, plus
    :data:`ONLINE_KEYS` when warnings run online, plus ``rollout.envs`` when it is not 1 (a
    batched decode may change float bits: :mod:`earlywarn.collect.vector`). It is what the rule
    passes to the job, so that changing an offline key (labels, ...) does not rerun the rollouts.

    With ``shift`` and ``seed`` (one shard), ``disagreement.enabled`` is resolved for that
    shard (:func:`disagreement_shifts` of the collection with that seed), so only the shards
    whose answer changes rerun when a collection's ``disagreement`` or ``fit.shift`` changes."""
    from earlywarn.collect.vector import n_envs
    from earlywarn.config import subset

    keys = [k for k in CONFIG_KEYS if k in cfg] + (list(ONLINE_KEYS) if online(cfg) else [])
    out = subset(cfg, keys + (["rollout.envs"] if n_envs(cfg) != 1 else []))
    if shift is not None and seed is not None and "disagreement" in out:
        names = [n for n, c in cfg["collections"].items() if int(c["seed"]) == int(seed)]
        out["disagreement"]["enabled"] = bool(names) and shift in disagreement_shifts(cfg, names[0])
    return out


def rollout_code(cfg: Mapping, pkg_dir=None) -> list[str]:
    """Package source files whose code determines a shard's bytes under ``cfg`` (the rollout
    rule's code inputs and the partial episodes' fingerprint): this module's imports and the
    policy backend's code, followed through every import; the offline half counts only when
    warnings run online."""
    from earlywarn.policies import backend
    from earlywarn.provenance import code_files

    skip = BOOKKEEPING + (() if online(cfg) else ("earlywarn.analysis",))
    return code_files(__name__, *backend(cfg["policy"]["backend"]).code, skip=skip, pkg_dir=pkg_dir)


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
    frames: list | None = None   # JPEG bytes of the policy's input image per step (capture.frames)


def run_episode(env, policy, shift: Shift, capture, *, reset_id: int, seed: int, max_steps: int,
                disagreement: dict | None = None, warnings=None, frames: bool = False,
                shift_name: str | None = None, on_step: Callable | None = None) -> EpisodeResult:
    """Run one episode of ``env`` (a :class:`earlywarn.collect.env.LiberoEnv`) from init state ``reset_id``.

    ``capture`` is an entered :class:`earlywarn.policies.capture.ActivationCapture` on the policy.
    ``disagreement`` = ``{"enabled", "samples", "sigma"}``: when enabled, the executed action and
    the disagreement samples come from one :meth:`~earlywarn.policies.base.Policy.act_with_samples`
    call (the mini-VLA: one batched decode; docs/rollout.md says what that changes); ``frames``:
    keep the policy's input image of every step (JPEG, :func:`earlywarn.traces.shard.encode_frame`);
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
    detector = EventDetector(task.targets, task.objects)
    preds = target_predicates(task.goal, task.targets)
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
            img = shift(policy.prepare(obs["agentview_image"]), reset_id, t)
            if jpegs is not None:
                jpegs.append(trace.encode_frame(img))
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
                detector.update(t, read_state(env, preds))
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
    timed_out = (not success) and (not aborted) and n == max_steps
    detector.end(n - 1, success, timed_out)
    tau, kind = failure_time(detector.events, success, n, aborted=aborted)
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
    at = {}                                   # a drop is confirmed after it settles, at its own step
    for ev in sorted(detector.events, key=lambda e: e["t"]):
        at[int(ev["t"])] = f"{at[int(ev['t'])]},{ev['kind']}" if int(ev["t"]) in at else ev["kind"]
    steps["event"] = [at.get(int(t)) for t in cols["t"]]
    if use_dis:
        steps["disagreement"] = np.asarray(dis, np.float32)
    if warnings is not None:
        steps["warning_active"] = np.asarray(warn_active, bool)
        steps["warning_onset"] = np.asarray(warn_onset, bool)
        steps["warning_score"] = np.asarray(warn_score, np.float32)
    row = {"success": bool(success), "n_steps": int(n), "failure_t": tau, "failure_kind": kind,
           "events": json.dumps(detector.events, sort_keys=True), "reset_id": int(reset_id),
           "instruction": instruction, "task_id": int(task.task_id), "seed": int(seed),
           "shift": shift_name or shift.name, "strength": float(shift.strength)}
    if warnings is not None:
        row["aborted"] = bool(aborted)
        row["abort_t"] = int(n - 1) if aborted else None
    return EpisodeResult(row, steps, acts[:n].copy(), jpegs[:n] if jpegs is not None else None)


# ---------------------------------------------------------------------------------------
# one shard
# ---------------------------------------------------------------------------------------
def _setup_logging(log_path) -> None:
    if log_path:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(log_path) if log_path else logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(logging.INFO)
    log.propagate = False


def run_shard(cfg: dict, shift: str, task: int, seed: int, resets, out_dir, partial_dir,
              log_path=None, policy=None, progress: bool = True, env_factory=None) -> Path:
    """Collect the episodes ``resets`` of one (policy, shift, task, seed) shard.

    Parameters
    ----------
    cfg : validated config (sections ``env``, ``shift``, ``capture``, ``disagreement``,
        ``policy``, ``warnings``).
    shift : shift name; task : task id; seed : collection seed (env seed and shift RNG key).
    resets : init-state indices, e.g. ``range(0, 20)``.
    out_dir : final shard directory; partial_dir : staging directory outside it.
    policy : a built :class:`~earlywarn.policies.base.Policy` (default: ``make_policy(cfg)``).
    env_factory : ``(cfg, task) -> env`` (default :class:`~earlywarn.collect.env.LiberoEnv`).

    ``rollout.envs`` = N > 1 collects the episodes with N environment worker processes around
    one batched policy (:class:`earlywarn.collect.vector.VectorRollout`); 1 is this process
    alone, one environment.
    """
    import torch
    from tqdm import tqdm

    from earlywarn import provenance
    from earlywarn.analysis.online import OnlineWarnings
    from earlywarn.collect.env import LiberoEnv
    from earlywarn.collect.vector import VectorRollout, n_envs
    from earlywarn.config import config_hash
    from earlywarn.policies import make_policy
    from earlywarn.policies.capture import ActivationCapture, resolve_layers
    from earlywarn.traces.writer import ShardWriter

    if log_path or not log.handlers:
        _setup_logging(log_path)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)
    resets = [int(r) for r in resets]
    t_start = time.time()
    if policy is None:
        policy = make_policy(cfg)
    desc = policy.describe()
    layers = resolve_layers(cfg["capture"]["layers"], policy.n_layers)
    sub = shard_config(cfg)
    spec = {"shift": shift, "task": int(task), "seed": int(seed), "resets": resets}
    fingerprint = {"config": sub, "spec": {k: v for k, v in spec.items() if k != "resets"},
                   "policy_sha256": desc.get("sha256"), "layers": layers,
                   "code": provenance.code_digest(rollout_code(cfg))}
    writer = ShardWriter(out_dir, partial_dir, fingerprint, layers, log=log.info)
    todo = [r for r in resets if r not in set(writer.done())]
    log.info(f"rollout: {policy.policy_id}/{shift}/task{task}/seed{seed}: {len(resets)} episodes, "
             f"{len(resets) - len(todo)} already finished, layers {layers[0]}..{layers[-1]}")
    sh = Shift(shift, cfg["shift"]["strength"], seed=seed, task=task, resample=cfg["shift"]["resample"])
    warnings = OnlineWarnings.from_config(cfg, layers)
    max_steps = int(cfg["env"]["max_steps"])
    successes = sum(bool(writer.episode_row(r)["success"]) for r in writer.done() if r in resets)
    bar = tqdm(total=len(resets), initial=len(resets) - len(todo), desc=f"{shift}/task{task}",
               unit="ep", file=sys.stderr, disable=not progress, mininterval=2.0)
    n_steps_run, t_loop = 0, time.time()

    def on_step(t, k=1):      # k env steps done (k > 1: one batched step of several envs)
        nonlocal n_steps_run
        n_steps_run += k
        if n_steps_run % 20 < k:
            bar.set_postfix(steps_s=f"{n_steps_run / max(time.time() - t_loop, 1e-9):.1f}",
                            succ=successes, refresh=False)

    eid_policy = policy.policy_id
    envs = n_envs(cfg)

    def record(r, res, t0):
        nonlocal successes
        eid = trace.episode_id(eid_policy, shift, task, seed, r)
        res.row.update({"episode_id": eid, "policy": eid_policy})
        res.steps["episode_id"] = eid
        writer.add_episode(r, res.row, res.steps, res.acts, res.frames)
        successes += int(res.row["success"])
        bar.update(1)
        bar.set_postfix(steps_s=f"{n_steps_run / max(time.time() - t_loop, 1e-9):.1f}", succ=successes)
        log.info(f"rollout: reset {r}: success={res.row['success']} n_steps={res.row['n_steps']} "
                 f"tau={res.row['failure_t']} kind={res.row['failure_kind']} ({time.time() - t0:.1f}s)")

    if todo and envs > 1:
        with ActivationCapture(policy.decoder_layers(), layers, cfg["capture"]["site"]) as cap:
            vec = VectorRollout(cfg, policy, sh, cap, task=task, seed=seed, resets=todo, n_envs=envs,
                                shift_name=shift, env_factory=env_factory,
                                on_step=lambda k: on_step(None, k))
            t0 = time.time()
            for r, res in vec:
                record(r, res, t0)
                t0 = time.time()
            task_info = vec.task_info
    elif todo:
        with (env_factory or LiberoEnv)(cfg, task) as env, \
                ActivationCapture(policy.decoder_layers(), layers, cfg["capture"]["site"]) as cap:
            task_info = env.task.to_dict()
            for r in todo:
                t0 = time.time()
                res = run_episode(env, policy, sh, cap, reset_id=r, seed=seed, max_steps=max_steps,
                                  disagreement=cfg.get("disagreement"), warnings=warnings,
                                  frames=bool(cfg["capture"].get("frames")),
                                  shift_name=shift, on_step=on_step)
                record(r, res, t0)
    else:
        from earlywarn.collect.env import configure_rendering, load_task
        configure_rendering(cfg["env"]["render_backend"])
        _, t_ = load_task(cfg["env"]["suite"], task)
        task_info = {"task_id": int(task), "name": t_.name, "instruction": t_.language}
    bar.close()
    ckpt = desc.get("checkpoint")
    inputs = [ckpt] if ckpt and Path(ckpt).is_file() else []
    manifest = provenance.collect(config_subset=sub, inputs=inputs, rule="rollout", extra={
        "policy": eid_policy, "policy_info": desc, "checkpoint_sha256": desc.get("sha256"),
        "site": cfg["capture"]["site"], "shift": sh.describe(), "task": task_info, "seed": int(seed),
        "resets": resets, "fingerprint_hash": config_hash(fingerprint),
        "online_warnings": warnings.describe() if warnings else None,   # (kind, layer) of a live monitor
        "descriptive": bool(warnings and warnings.response == "abort"),
        "envs": envs,                 # environments decoded together per step (rollout.envs)
        "wall_s": round(time.time() - t_start, 1)})
    path = writer.finalize(resets, manifest)
    log.info(f"rollout: done in {time.time() - t_start:.1f}s, {successes}/{len(resets)} successes")
    return path
