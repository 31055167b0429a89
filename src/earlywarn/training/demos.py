"""Demonstrations for the mini-VLA: scripted-expert rollouts rendered at the policy's input.

``demos.shards`` files per task, ``results/policy/minivla/demos/task{t}_part{k}.npz`` (rule
``demos``, one job each, so they record in parallel), part ``k`` holding every recorded step of
the episodes over the scenes ``range(start, stop, demos.stride)[k::shards]``.

Scenes (``demos.placement``): ``fresh`` (the default) draws each scene from LIBERO's own
placement sampler, ``env.seed(s); env.reset()`` with no benchmark init state loaded, for the
placement seeds ``s`` in ``demos.placements`` (or the task's own range in
``demos.task_placements``); the config check refuses seeds that are a
collection's seed or a fresh collection's placement seed. Each drawn scene is compared with
every benchmark init state of its task (:func:`earlywarn.collect.placement.check_fresh`): one
that is not farther from its nearest benchmark state than the benchmark states' own
nearest-neighbour spacing is left out (logged, its seed in ``skipped``), so no demonstration
starts from an evaluation scene or its neighbour. ``benchmark`` demonstrates init states
``demos.resets`` instead (refused where they overlap a collection's).

``images``   (N, S, S, 3) uint8 — the agentview camera (rendered at ``env.camera_size``),
             prepared exactly as :meth:`MiniVLA.prepare` does (180° rotation, resize to S =
             ``train.model.image_size``)
``actions``  (N, 7) float32 — the expert's action at that state (the training label)
``proprio``  (N, 11) float32 — the robot state at that step (end-effector xyz, orientation, the two finger
             joints: :func:`earlywarn.policies.minivla.policy.proprio_from_obs`), for the proprio token
``executed`` (N, 7) float32 — what was sent to the env: the label plus Gaussian noise
             (std ``demos.noise``) on the 6 arm dims, clipped to [-1, 1]; the gripper is never
             perturbed. The noise drives the arm off the expert's path, so the data holds
             recovery states, while the labels stay the expert's corrections.
``dip``      (N,) bool — the steps whose executed arm action was a recovery dip (below)
``episode``  (N,) int32 index into the per-episode arrays ``reset``, ``success``, ``steps``,
             ``states`` (E, 1 + nq + nv) float64 (the scene each episode started from: the fresh
             draw or the benchmark state), ``nearest`` (E,) int32 and ``distance`` (E,) float64
             (its nearest benchmark init state and the distance, qpos)
``instruction`` (str), ``task`` (int), ``seed`` (int), ``placement`` (str), ``spacing`` (float:
the benchmark states' nearest-neighbour spacing), ``skipped`` (placement seeds left out)

Recovery dips (``demos.dip``): in a fraction ``dip.fraction`` of the episodes, for ``dip.length``
control steps from a step drawn in ``dip.start``, the executed arm action is replaced by a plain
descent (z = -1, no translation in x or y, no rotation; the gripper stays the expert's). That is
the cloned policy's measured failure on the can tasks (it stops its approach a few cm short and
descends, then presses on the table with the gripper open; docs/policy.md): the expert's labels
from the state the dip leaves, rise and move on, are the recovery the demos otherwise never show.
The dip's labels stay the expert's; dipped episodes that fail are dropped by ``train.only_success``
like any other.

Noise is drawn from ``numpy.random.default_rng(SeedSequence([seed, task, reset]))``, the dip from
``SeedSequence([seed, task, reset, 1])`` (so an episode without a dip is the same as before dips
existed), and the env is seeded with ``seed``, so a file is a pure function of (config, code). Episodes are kept whether
or not they succeed (labels are the expert's either way); ``train.only_success`` can drop the
failed ones.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from earlywarn.collect.env import LiberoEnv, IMAGE_KEY
from earlywarn.config import check_dip
from earlywarn.collect.placement import PlacementError, benchmark_spacing, check_fresh, nearest_benchmark
from earlywarn.training.expert import ScriptedExpert
from earlywarn.policies.minivla.policy import prepare_image, proprio_from_obs


def noise_rng(seed: int, task: int, reset: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(task), int(reset)]))


DIP_ACTION = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])


def dip_window(dip: Optional[dict], seed: int, task: int, reset: int) -> tuple[int, int]:
    """``[start, stop)`` control steps of the episode's recovery dip (``(0, 0)``: none), drawn
    from ``SeedSequence([seed, task, reset, 1])`` with probability ``dip["fraction"]``; ``start``
    uniform in ``dip["start"]`` and the length in ``dip["length"]`` (both inclusive ranges)."""
    if not dip or float(dip.get("fraction", 0)) <= 0:
        return 0, 0
    check_dip(dip)                                  # the parse-time rule, for direct callers too
    (s0, s1), (l0, l1) = dip["start"], dip["length"]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(task), int(reset), 1]))
    if rng.random() >= float(dip["fraction"]):
        return 0, 0
    t0 = int(rng.integers(int(s0), int(s1) + 1))
    return t0, t0 + int(rng.integers(int(l0), int(l1) + 1))


def record_episode(env: LiberoEnv, task: int, reset: int, seed: int, noise: float, image_size: int,
                   max_steps: Optional[int] = None, expert: Optional[ScriptedExpert] = None,
                   check: bool = False, where: str = "demos", spacing: float | None = None,
                   dip: Optional[dict] = None) -> dict:
    """One noisy expert episode on a rendering :class:`LiberoEnv`; returns its arrays and
    ``scene`` (the nearest benchmark init state and its distance).

    ``dip``: the ``demos.dip`` config (recovery dips; None or fraction 0: none).

    ``reset`` is an init state, or a placement seed on an env with ``placement="fresh"``;
    ``check``: raise :class:`~earlywarn.collect.placement.PlacementError` before any step if the
    scene neighbours a benchmark init state of the task (``spacing``: the task's, if known)."""
    obs = env.reset(reset, seed)
    if check:
        scene = check_fresh(env.placement_state, env.init_states, env.nq, where=where, spacing=spacing)
    else:
        i, d = nearest_benchmark(env.placement_state, env.init_states, env.nq)
        scene = {"nearest": i, "distance": d}
    ex = expert or ScriptedExpert(env.inner, task)
    ex.reset(env.inner)
    rng = noise_rng(seed, task, reset)
    d0, d1 = dip_window(dip, seed, task, reset)
    imgs, labels, execd, prop = [], [], [], []
    success = False
    for t in range(int(max_steps or env.max_steps)):
        imgs.append(prepare_image(obs[IMAGE_KEY], image_size))
        prop.append(proprio_from_obs(obs))
        a = ex.act(obs)
        e = a.copy()
        if noise > 0:
            e[:6] = np.clip(e[:6] + rng.normal(0.0, noise, 6), -1.0, 1.0)
        if d0 <= t < d1:
            e[:6] = DIP_ACTION
        labels.append(a)
        execd.append(e)
        obs, _, _, _ = env.step(e)
        if env.check_success():
            success = True
            break
    return {"images": np.stack(imgs), "actions": np.asarray(labels, np.float32),
            "executed": np.asarray(execd, np.float32), "proprio": np.asarray(prop, np.float32),
            "dip": (np.arange(len(labels)) >= d0) & (np.arange(len(labels)) < d1), "success": success, "steps": len(labels), "scene": scene}


def task_placements(dcfg: dict, task: int) -> list[int]:
    """``[start, stop)`` of the placement seeds demonstrated on ``task``: its entry in
    ``demos.task_placements`` if it has one (keys are task ids, int or str), else
    ``demos.placements``."""
    per = {int(k): v for k, v in (dcfg.get("task_placements") or {}).items()}
    return [int(v) for v in per.get(int(task), dcfg["placements"])]


def demo_resets(dcfg: dict, task: int) -> list[int]:
    """The scenes demonstrated on ``task``: placement seeds (``placement: fresh``, see
    :func:`task_placements`) or init states (``placement: benchmark``)."""
    a, b = task_placements(dcfg, task) if dcfg.get("placement", "fresh") == "fresh" else dcfg["resets"]
    return list(range(int(a), int(b), int(dcfg["stride"])))


def record_task(cfg: dict, task: int, out: str | Path, progress: bool = True, part: int = 0) -> dict:
    """Record part ``part`` (of ``demos.shards``) of the demos of one task into ``out`` (npz,
    written atomically). Returns a summary."""
    dcfg = cfg["demos"]
    size = int(cfg["train"]["model"]["image_size"])
    shards = int(dcfg.get("shards", 1))
    if not 0 <= int(part) < shards:
        raise ValueError(f"demos: part {part} outside 0..demos.shards-1 = {shards - 1}")
    resets = demo_resets(dcfg, task)[int(part)::shards]
    if not resets:
        raise ValueError(f"demos: part {part} gets no init state (demos.shards = {shards} > "
                         f"{len(demo_resets(dcfg, task))} scenes from demos.placements (or resets)/stride)")
    eps = []
    t0 = time.time()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(resets), desc=f"demos task {task} part {part}", unit="ep")
    placement = str(dcfg.get("placement", "fresh"))
    kept, skipped, states, nearest, dist = [], [], [], [], []
    with LiberoEnv(cfg, task, placement=placement) as env:
        spacing = benchmark_spacing(env.init_states, env.nq)
        ex = None
        for r in resets:
            where = f"demos: task {task} placement seed {r}"
            ep = None
            try:
                ep = record_episode(env, task, r, int(dcfg["seed"]), float(dcfg["noise"]), size,
                                    max_steps=dcfg.get("max_steps") or None, expert=ex,
                                    check=(placement == "fresh"), where=where, spacing=spacing,
                                    dip=dcfg.get("dip"))
            except PlacementError as err:
                skipped.append(r)
                print(f"{err}: left out", file=sys.stderr)
            if ep is not None:
                eps.append(ep)
                kept.append(r)
                states.append(env.placement_state.copy())
                nearest.append(ep["scene"]["nearest"])
                dist.append(ep["scene"]["distance"])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=sum(e["success"] for e in eps), skipped=len(skipped),
                                steps=ep["steps"] if ep else 0)
        instruction = env.task.instruction
    if not eps:
        raise ValueError(f"demos: task {task} part {part}: every placement seed was left out "
                         f"({skipped}): none is farther than {spacing:.4f} from the benchmark init states")
    if bar is not None:
        bar.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.npz")
    np.savez(tmp,
             images=np.concatenate([e["images"] for e in eps]),
             actions=np.concatenate([e["actions"] for e in eps]),
             executed=np.concatenate([e["executed"] for e in eps]),
             proprio=np.concatenate([e["proprio"] for e in eps]),
             dip=np.concatenate([e["dip"] for e in eps]),
             episode=np.concatenate([np.full(e["steps"], i, np.int32) for i, e in enumerate(eps)]),
             reset=np.asarray(kept, np.int32), states=np.stack(states),
             nearest=np.asarray(nearest, np.int32), distance=np.asarray(dist, np.float64),
             placement=np.asarray(placement), spacing=np.asarray(spacing),
             skipped=np.asarray(skipped, np.int64),
             success=np.asarray([e["success"] for e in eps], bool),
             steps=np.asarray([e["steps"] for e in eps], np.int32),
             instruction=np.asarray(instruction), task=np.asarray(int(task)),
             seed=np.asarray(int(dcfg["seed"])))
    tmp.replace(out)
    return {"task": int(task), "part": int(part), "placement": placement, "episodes": len(eps),
            "skipped": len(skipped), "min_distance": round(min(dist), 4), "spacing": round(spacing, 4),
            "successes": int(sum(e["success"] for e in eps)),
            "dipped": int(sum(e["dip"].any() for e in eps)),
            "dipped_successes": int(sum(e["dip"].any() and e["success"] for e in eps)),
            "frames": int(sum(e["steps"] for e in eps)), "wall_s": round(time.time() - t0, 1)}


def load_demos(paths, only_success: bool = False) -> dict:
    """Concatenate demo files (in the given order) → images, actions, proprio, instructions per
    frame (``proprio`` is None if a file predates it)."""
    imgs, acts, instr, eps, prop = [], [], [], [], []
    for i, p in enumerate(paths):
        with np.load(p) as z:
            keep = np.ones(len(z["actions"]), bool)
            if only_success:
                keep = z["success"][z["episode"]]
            imgs.append(z["images"][keep])
            acts.append(z["actions"][keep])
            prop.append(z["proprio"][keep] if "proprio" in z.files else None)
            instr += [str(z["instruction"])] * int(keep.sum())
            eps.append(z["episode"][keep] + 1000 * i)   # episode ids unique across files
    proprio = None if any(p is None for p in prop) else np.concatenate(prop).astype(np.float64)
    return {"images": np.concatenate(imgs), "actions": np.concatenate(acts).astype(np.float64),
            "proprio": proprio, "instructions": instr, "episode": np.concatenate(eps)}


def main(argv=None) -> int:
    import argparse
    import json
    from earlywarn.config import load_config

    ap = argparse.ArgumentParser(description="record scripted-expert demonstrations of one task")
    ap.add_argument("--config", default=None)
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    cfg = load_config(a.config)
    print(json.dumps(record_task(cfg, a.task, a.out, part=a.part)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
