"""Small contract-format shards with a planted failure signal (for tests and dry/real runs).

Every activation row is Gaussian noise; in a failed episode the rows before τ additionally
carry ``signal[layer] · ramp(t) · v`` along a fixed unit vector ``v``, with
``ramp(t) = max(0, 1 − (τ − 1 − t) / ramp_steps)`` for t < τ (so the steps just before the
failure's onset τ stand out, the last one most), and the post-failure rows (t ≥ τ) carry ``post_signal · v`` (so treating post-failure steps wrongly changes the
metrics). A layer with ``signal = 0`` is a null layer (AUROC ≈ 0.5). Two more plants make the
studies that a clock must not win (``tests/workflow/test_clock_studies.py``): ``clock`` adds
``clock · (t / 50) · w`` plus a per-task offset to every row (the activations know the elapsed
time and the task, nothing about failure), and ``doom`` adds ``doom · v`` to every row of a
failed episode before τ (a pre-failure signal present from the first step, whatever the time). Everything is drawn from
``numpy.random.SeedSequence((seed, task, reset, shift index))``: same arguments, same bytes.

The world state (``world.parquet``, trace version 3) is made so that the label stage's detectors
(:mod:`earlywarn.analysis.detectors`) find exactly the planted τ as the failure's onset: one goal
term (the block onto the plate) whose distance falls 2 cm a step (an improvement every step; in an
episode longer than 100 steps 2 m over the episode, so the block stays inside the contract's
workspace, :data:`~earlywarn.traces.contract.WORKSPACE`); a
successful episode satisfies it at its last step; a failed one either lets the block go at τ
(it falls 10 cm, 30 cm from the hand, and stays: an unrecovered drop, confirmed 3 steps later; the
hand rises 50 cm and stays)
or keeps improving to the step limit (a timeout, τ = the last step). Each episode's planted τ is
kept in the extra ``planted_tau`` column of its episodes row.

The steps also record a robot state (:data:`~earlywarn.traces.shard.ROBOT_STATE_COLS`, trace
version 2): a slow random walk of the end effector, a unit quaternion and two finger joints, all
uninformative unless ``state_signal`` lowers ``eef_z`` by ``state_signal · ramp(t)`` (plus
``state_signal`` after τ). The frames (:func:`synthetic_frames`) may likewise carry the failure
signal (``image_signal``: a dark square that grows with ``ramp(t)``), so the observation-only
baselines can be tested against a trace whose activations carry nothing. The state and the
frames draw from their own seed sequences, so the activations do not depend on them.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.traces.shard import (ACTION_COLS, EXECUTED_COLS, ROBOT_STATE_COLS, episode_id, pos_columns, shard_dir,
                                    term_column, write_shard)

#: the step features of a synthetic imported shard (:func:`write_imported`)
IMPORTED_FEATURES = ("gripper_width", "speed")

SHIFT_INDEX = {"clean": 0, "occlusion": 1, "jitter": 2, "color": 3}
#: the world spec of every synthetic shard (the manifest's ``world``)
WORLD_SPEC = {"objects": ["block_1", "bowl_1"], "targets": ["block_1"],
              "terms": [{"i": 0, "pred": ["on", "block_1", "plate_1"], "kind": "on", "object": "block_1",
                         "dest": "plate_1", "unit": "m"}]}
#: default success probability per shift (color: never fails, as in the study)
DEFAULT_SUCCESS = {"clean": 0.6, "occlusion": 0.2, "jitter": 0.4, "color": 1.0}


def make_shard(policy: str, shift: str, task: int, seed: int, resets: Sequence[int],
               layers: Sequence[int] = (0, 1, 2), d: int = 16,
               signal: Mapping[int, float] | None = None, post_signal: float = 2.0,
               success_p: float | Mapping[int, float] | None = None, steps_range: tuple[int, int] = (40, 70),
               ramp_steps: int = 15, disagreement: bool = True, strength: float = 0.35,
               shift_offset: float = 0.0, state_signal: float = 0.0, clock: float = 0.0, doom: float = 0.0):
    """→ (episodes, steps, activations, world) DataFrames/arrays for one shard. ``shift_offset`` adds
    ``shift_offset · u`` to every row (a fixed unit vector ``u``: what the shift itself does to
    the activations, the same in failed and successful episodes); ``state_signal`` plants the
    failure signal in the robot state's ``eef_z`` (module docstring)."""
    signal = dict(signal) if signal is not None else {l: (0.0 if i == 0 else 1.5 * i) for i, l in enumerate(layers)}
    if isinstance(success_p, Mapping):              # per task: only the task says how likely failure is
        success_p = success_p.get(int(task), success_p.get(str(task)))
    p = DEFAULT_SUCCESS.get(shift, 0.5) if success_p is None else success_p
    vrng = np.random.default_rng(12345)
    v = vrng.standard_normal(d)
    v /= np.linalg.norm(v)
    u = np.random.default_rng(54321).standard_normal(d)
    u /= np.linalg.norm(u)
    w = np.random.default_rng(777).standard_normal(d)
    w -= (w @ v) * v
    w /= np.linalg.norm(w)
    task_offset = np.random.default_rng([999, int(task)]).standard_normal(d)
    ep_rows, step_frames, world_frames, acts = [], [], [], {l: [] for l in layers}
    row0 = 0
    for reset in resets:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(task), int(reset), SHIFT_INDEX.get(shift, 9)]))
        n = int(rng.integers(steps_range[0], steps_range[1] + 1))
        success = bool(rng.random() < p)
        eid = episode_id(policy, shift, task, seed, reset)
        t = np.arange(n)
        if success:
            tau, kind = None, None
            ramp = np.zeros(n)
            post = np.zeros(n, bool)
        else:
            timeout = bool(rng.random() < 0.3)
            tau = n - 1 if timeout else int(rng.integers(n // 2, n - 5))
            kind = "timeout" if timeout else "drop"
            ramp = np.clip(1.0 - (tau - 1 - t) / ramp_steps, 0.0, 1.0) * (t < tau)
            post = t >= tau
        ep_rows.append({"episode_id": eid, "policy": policy, "shift": shift, "strength": strength,
                        "task_id": int(task), "instruction": f"synthetic task {task}", "seed": int(seed),
                        "reset_id": int(reset), "success": success, "n_steps": n, "planted_tau": tau})
        world_frames.append(_world(n, success, tau if kind == "drop" else None))
        st = pd.DataFrame({"episode_id": eid, "t": t.astype(np.int32), "row": np.arange(row0, row0 + n)})
        act = rng.standard_normal((n, len(ACTION_COLS))).astype(np.float32) * 0.1
        for i, c in enumerate(ACTION_COLS):
            st[c] = act[:, i]
        for i, c in enumerate(EXECUTED_COLS):
            st[c] = act[:, i]
        st["reward"] = np.float32(0.0)
        st["done"] = t == n - 1
        if disagreement:
            st["disagreement"] = (0.3 * ramp + 0.5 * rng.random(n)).astype(np.float32)
        for c, col in zip(ROBOT_STATE_COLS, _robot_state(seed, task, reset, shift, n, ramp, post, state_signal).T):
            st[c] = col
        step_frames.append(st)
        for l in layers:
            x = rng.standard_normal((n, d))
            x += signal.get(l, 0.0) * ramp[:, None] * v[None, :]
            x[post] += post_signal * v
            if clock:
                x += clock * (t[:, None] / 50.0) * w[None, :] + 0.5 * task_offset[None, :]
            if doom and not success:
                x[~post] += doom * v
            if shift_offset:
                x += shift_offset * u
            acts[l].append(x.astype(np.float16))
        row0 += n
    episodes = pd.DataFrame(ep_rows)
    episodes["planted_tau"] = episodes["planted_tau"].astype("Int64")
    steps = pd.concat(step_frames, ignore_index=True)
    world = pd.concat(world_frames, ignore_index=True)
    return episodes, steps, {l: np.concatenate(a) for l, a in acts.items()}, world


def _world(n: int, success: bool, drop_at: int | None) -> pd.DataFrame:
    """World rows of one synthetic episode (module docstring): the held block moves 2 cm a step
    toward the plate; ``drop_at``: it is let go there, falls 10 cm and stays, the hand rising 10 cm a
    step for 5 steps."""
    t = np.arange(n, dtype=np.float64)
    plate = np.array([0.5, 0.0, 1.0])
    speed = 0.02 if n <= 100 else 2.0 / (n - 1)                      # long episodes: stay in the workspace
    x = plate[0] - speed * ((n - 1) - t) - (0.0 if success else 0.1)  # at the plate at the end (success)
    block = np.stack([x, np.zeros(n), np.full(n, plate[2])], axis=1)
    eef = block + [0.0, 0.0, 0.01]
    held = np.ones(n, bool)
    if drop_at is not None:
        k = np.arange(n) - drop_at
        block[drop_at:, 0] = block[drop_at, 0]                          # no progress once let go
        block[drop_at:, 2] = plate[2] - 0.05 * np.clip(k[drop_at:], 0, 2)
        eef[drop_at:] = block[drop_at] + [0.0, 0.0, 0.01]
        eef[drop_at:, 2] += 0.1 * np.minimum(k[drop_at:], 5)           # 50 cm up, then still (in the workspace)
        held[drop_at:] = False
    if success:
        held[-1] = False                                                 # placed and let go
    dist = np.linalg.norm(block - plate, axis=1)
    sat = np.zeros(n, bool)
    if success:
        sat[-1] = True
        dist[-1] = 0.0
    w = pd.DataFrame({"eef_x": eef[:, 0], "eef_y": eef[:, 1], "eef_z": eef[:, 2],
                      "finger": np.where(held, 0.02, 0.04), "grasp": np.where(held, "block_1", ""),
                      "touch": np.where(held, "block_1", "")})
    for c, v in zip(pos_columns("block_1"), block.T):
        w[c] = v
    for c, v in zip(pos_columns("bowl_1"), (np.full(n, -0.3), np.full(n, 0.2), np.full(n, plate[2]))):
        w[c] = v
    w[term_column(0, "sat")] = sat
    w[term_column(0, "dist")] = dist
    w[term_column(0, "reach")] = np.linalg.norm(block - eef, axis=1)
    for c in w.columns:
        if w[c].dtype == float:
            w[c] = w[c].astype(np.float32)
    return w


def _robot_state(seed: int, task: int, reset: int, shift: str, n: int, ramp: np.ndarray, post: np.ndarray,
                 state_signal: float) -> np.ndarray:
    """(n, 9) float32 robot state of one episode (columns of ROBOT_STATE_COLS), from its own seed
    sequence: a random-walk end effector, a unit quaternion, two finger joints; ``eef_z`` is
    lowered by ``state_signal · ramp`` before τ and by ``state_signal`` after it."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(task), int(reset),
                                                        SHIFT_INDEX.get(shift, 9), 1]))
    pos = np.array([0.0, 0.0, 1.0]) + np.cumsum(0.005 * rng.standard_normal((n, 3)), axis=0)
    pos[:, 2] -= state_signal * (ramp + post)
    q = np.array([0.0, 1.0, 0.0, 0.0]) + 0.02 * rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    fingers = 0.02 + 0.01 * rng.random((n, 1)) * np.array([[1.0, -1.0]])
    return np.hstack([pos, q, fingers]).astype(np.float32)


def failure_ramp(episodes: pd.DataFrame, steps: pd.DataFrame, ramp_steps: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """``(ramp, post)`` of every row of ``steps`` (n,): ``ramp(t)`` of the module docstring
    before τ (0 in successful episodes) and whether the row is at or after τ, from ``planted_tau``."""
    ft = episodes.set_index("episode_id")["planted_tau"]
    tau = pd.to_numeric(ft.reindex(steps["episode_id"]), errors="coerce").to_numpy(float)
    t = steps["t"].to_numpy(float)
    with np.errstate(invalid="ignore"):
        ramp = np.where(np.isfinite(tau), np.clip(1.0 - (tau - 1 - t) / ramp_steps, 0.0, 1.0) * (t < tau), 0.0)
        post = np.isfinite(tau) & (t >= tau)
    return ramp, post


def synthetic_frames(steps: pd.DataFrame, size: int = 32, episodes: pd.DataFrame | None = None,
                     image_signal: float = 0.0, ramp_steps: int = 15, seed: int = 0) -> list[bytes]:
    """JPEG frames for the rows of ``steps``: a flat image whose colour encodes the step (for
    the label audit's contact sheets on synthetic shards).

    With ``image_signal`` > 0 (and ``episodes``, for τ) each frame also gets pixel noise and a
    black square in its top-left corner whose side is ``image_signal · ramp(t) · size / 2``
    pixels (``size / 2 · image_signal`` after τ): the failure signal lives in the image alone.
    """
    from earlywarn.traces.shard import encode_frame

    if image_signal and episodes is not None:
        ramp, post = failure_ramp(episodes, steps, ramp_steps)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    else:
        ramp = post = None
    out = []
    for i, t in enumerate(steps["t"].to_numpy()):
        img = np.zeros((size, size, 3), np.uint8)
        img[..., 0] = (7 * int(t)) % 256
        img[size // 4: 3 * size // 4, size // 4: 3 * size // 4, 1] = 200
        if ramp is not None:
            img = np.clip(img.astype(np.int16) + 60 + rng.integers(-40, 41, img.shape), 0, 255).astype(np.uint8)
            side = int(round(image_signal * (1.0 if post[i] else ramp[i]) * size / 2))
            img[:side, :side] = 0
        out.append(encode_frame(img))
    return out


def write_study(root: str | Path, cfg: Mapping, layers: Sequence[int] = (0, 1, 2), d: int = 16,
                image_signal: float = 0.0, **kw) -> list[Path]:
    """Write one synthetic shard for every (collection, shift, task) of a validated config at
    ``{root}/{policy}/{shift}/task{t}/seed{s}`` (the rollout stage's layout), with frames when
    ``capture.frames`` is set (``image_signal``: see :func:`synthetic_frames`). Returns the paths."""
    from earlywarn.config import collection_strength

    policy = cfg["policy"]["backend"]
    out = []
    for name, col in cfg["collections"].items():
        resets = list(range(*col["resets"]))
        for shift in col["shifts"]:
            for task in cfg["env"]["tasks"]:
                path = shard_dir(root, policy, shift, task, col["seed"])
                if (path / "manifest.json").is_file() and path in out:
                    continue
                kw_ = {"strength": collection_strength(cfg, col), **kw}
                e, s, a, w = make_shard(policy, shift, task, col["seed"], resets, layers=layers, d=d, **kw_)
                manifest = {"policy": policy, "site": cfg["capture"]["site"], "checkpoint_sha256": "synthetic",
                            "synthetic": True, "created": "1970-01-01T00:00:00+00:00", "world": WORLD_SPEC}
                frames = (synthetic_frames(s, episodes=e, image_signal=image_signal, seed=col["seed"])
                          if cfg.get("capture", {}).get("frames") else None)
                out.append(write_shard(path, e, s, a, manifest, w, frames=frames))
    return out


def write_imported(path: str | Path, policy: str = "released_vla", task: int = 0, n_episodes: int = 4,
                   features: Sequence[str] = IMPORTED_FEATURES, layers: Sequence[int] = (0,), d: int = 8,
                   failure_times: bool = True, steps_range: tuple[int, int] = (12, 20), seed: int = 0) -> Path:
    """A synthetic *imported* shard (manifest ``trace_kind: imported``; ``docs/trace_contract.md``):
    what an importer of released rollouts writes, for the contract's tests. Episodes alternate
    success and failure; a failure's ``failure_t`` is drawn in the episode (null for the last
    failure, as a source without that episode's time; null everywhere without ``failure_times``).
    Steps hold ``feat_<name>`` per feature (float32), activations are Gaussian float16."""
    import json

    import pyarrow as pa

    from earlywarn.traces import contract
    from earlywarn.traces.shard import _write_parquet, atomic_dir, layer_file, sha256_file

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(task), 77]))
    n = rng.integers(steps_range[0], steps_range[1] + 1, n_episodes).astype(np.int32)
    success = np.arange(n_episodes) % 2 == 0
    fails = np.flatnonzero(~success)
    ft = [None] * n_episodes
    for k in fails[:-1] if len(fails) > 1 else fails[:0]:
        ft[k] = int(rng.integers(0, n[k]))
    if not failure_times:
        ft = [None] * n_episodes
    ids = [f"{policy}/imported/t{int(task)}/e{i:03d}" for i in range(n_episodes)]
    eps = {"episode_id": ids, "policy": [policy] * n_episodes, "shift": ["clean"] * n_episodes,
           "strength": [0.0] * n_episodes, "task_id": [int(task)] * n_episodes,
           "instruction": [f"released task {task}"] * n_episodes, "seed": [int(seed)] * n_episodes,
           "reset_id": list(range(n_episodes)), "success": success.tolist(), "n_steps": n.tolist(),
           "failure_t": ft, "failure_kind": [None if s else "unknown" for s in success],
           "source_episode": [f"episode_{i:05d}" for i in range(n_episodes)]}
    rows = int(n.sum())
    steps = {"episode_id": np.repeat(ids, n).tolist(),
             "t": np.concatenate([np.arange(k) for k in n]).astype(np.int32) if rows else np.zeros(0, np.int32),
             "row": np.arange(rows, dtype=np.int64)}
    for f in features:
        steps[f"feat_{f}"] = rng.standard_normal(rows).astype(np.float32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(path, f".{path.name}.tmp-") as tmp:
        for name, data, file in ((contract.EPISODES, eps, contract.EPISODES), (contract.STEPS, steps, contract.STEPS)):
            sch = contract.schema(file, {"features": list(features)}, contract.IMPORTED)
            _write_parquet(pa.Table.from_pydict({k: data[k] for k in sch.names}, schema=sch), tmp / name)
        if layers:
            (tmp / "activations").mkdir()
        for layer in layers:
            np.save(tmp / layer_file(layer), rng.standard_normal((rows, d)).astype(np.float16))
        files = {f.relative_to(tmp).as_posix(): sha256_file(f) for f in sorted(tmp.rglob("*")) if f.is_file()}
        man = {"trace_version": contract.TRACE_VERSION, "trace_kind": contract.IMPORTED, "policy": policy,
               "site": "hidden" if layers else "", "layers": sorted(int(x) for x in layers), "d": int(d) if layers else 0,
               "dtype": "float16", "n_episodes": int(n_episodes), "n_rows": rows, "frames": False,
               "features": list(features), "failure_times": bool(failure_times),
               "source": {"format": "synthetic", "path": "", "files": {}}, "synthetic": True,
               "created": "1970-01-01T00:00:00+00:00", "files": files}
        (tmp / "manifest.json").write_text(json.dumps(man, indent=2, sort_keys=True))
    return path


def main(argv=None) -> None:
    """``python -m earlywarn.traces.synthetic ROOT [--config config.yaml] [--layers 0,1,2] [--d 16]``"""
    import argparse

    from earlywarn.config import load_config

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("root", help="rollout root, e.g. results/rollouts")
    ap.add_argument("--config", default=None)
    ap.add_argument("--layers", default="0,1,2")
    ap.add_argument("--d", type=int, default=16)
    a = ap.parse_args(argv)
    cfg = load_config(a.config)
    paths = write_study(a.root, cfg, layers=[int(x) for x in a.layers.split(",")], d=a.d)
    print(f"wrote {len(paths)} synthetic shards under {a.root}")


if __name__ == "__main__":
    main()
