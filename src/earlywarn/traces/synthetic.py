"""Small contract-format shards with a planted failure signal (for tests and dry/real runs).

Every activation row is Gaussian noise; in a failed episode the rows before τ additionally
carry ``signal[layer] · ramp(t) · v`` along a fixed unit vector ``v``, with
``ramp(t) = max(0, 1 − (τ − t) / ramp_steps)`` (so the steps just before τ stand out), and the
post-failure rows carry ``post_signal · v`` (so treating post-failure steps wrongly changes the
metrics). A layer with ``signal = 0`` is a null layer (AUROC ≈ 0.5). Everything is drawn from
``numpy.random.SeedSequence((seed, task, reset, shift index))``: same arguments, same bytes.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.traces.shard import ACTION_COLS, EXECUTED_COLS, episode_id, shard_dir, write_shard

SHIFT_INDEX = {"clean": 0, "occlusion": 1, "jitter": 2, "color": 3}
#: default success probability per shift (color: never fails, as in the study)
DEFAULT_SUCCESS = {"clean": 0.6, "occlusion": 0.2, "jitter": 0.4, "color": 1.0}


def make_shard(policy: str, shift: str, task: int, seed: int, resets: Sequence[int],
               layers: Sequence[int] = (0, 1, 2), d: int = 16,
               signal: Mapping[int, float] | None = None, post_signal: float = 2.0,
               success_p: float | None = None, steps_range: tuple[int, int] = (40, 70),
               ramp_steps: int = 15, disagreement: bool = True, strength: float = 0.35,
               shift_offset: float = 0.0):
    """→ (episodes, steps, activations) DataFrames/arrays for one shard. ``shift_offset`` adds
    ``shift_offset · u`` to every row (a fixed unit vector ``u``: what the shift itself does to
    the activations, the same in failed and successful episodes)."""
    signal = dict(signal) if signal is not None else {l: (0.0 if i == 0 else 1.5 * i) for i, l in enumerate(layers)}
    p = DEFAULT_SUCCESS.get(shift, 0.5) if success_p is None else success_p
    vrng = np.random.default_rng(12345)
    v = vrng.standard_normal(d)
    v /= np.linalg.norm(v)
    u = np.random.default_rng(54321).standard_normal(d)
    u /= np.linalg.norm(u)
    ep_rows, step_frames, acts = [], [], {l: [] for l in layers}
    row0 = 0
    for reset in resets:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(task), int(reset), SHIFT_INDEX.get(shift, 9)]))
        n = int(rng.integers(steps_range[0], steps_range[1] + 1))
        success = bool(rng.random() < p)
        eid = episode_id(policy, shift, task, seed, reset)
        t = np.arange(n)
        if success:
            tau, kind, events = None, None, []
            ramp = np.zeros(n)
            post = np.zeros(n, bool)
        else:
            timeout = bool(rng.random() < 0.3)
            tau = n - 1 if timeout else int(rng.integers(n // 2, n - 5))
            kind = "timeout" if timeout else "drop"
            events = [] if timeout else [{"kind": "drop", "t": tau}]
            ramp = np.clip(1.0 - (tau - t) / ramp_steps, 0.0, 1.0) * (t <= tau)
            post = t > tau
        ep_rows.append({"episode_id": eid, "policy": policy, "shift": shift, "strength": strength,
                        "task_id": int(task), "instruction": f"synthetic task {task}", "seed": int(seed),
                        "reset_id": int(reset), "success": success, "n_steps": n,
                        "failure_t": tau, "failure_kind": kind, "events": json.dumps(events)})
        st = pd.DataFrame({"episode_id": eid, "t": t.astype(np.int32), "row": np.arange(row0, row0 + n)})
        act = rng.standard_normal((n, len(ACTION_COLS))).astype(np.float32) * 0.1
        for i, c in enumerate(ACTION_COLS):
            st[c] = act[:, i]
        for i, c in enumerate(EXECUTED_COLS):
            st[c] = act[:, i]
        st["reward"] = np.float32(0.0)
        st["done"] = t == n - 1
        st["event"] = [("drop" if (not success and kind == "drop" and ti == tau) else None) for ti in t]
        if disagreement:
            st["disagreement"] = (0.3 * ramp + 0.5 * rng.random(n)).astype(np.float32)
        step_frames.append(st)
        for l in layers:
            x = rng.standard_normal((n, d))
            x += signal.get(l, 0.0) * ramp[:, None] * v[None, :]
            x[post] += post_signal * v
            if shift_offset:
                x += shift_offset * u
            acts[l].append(x.astype(np.float16))
        row0 += n
    episodes = pd.DataFrame(ep_rows)
    episodes["failure_t"] = episodes["failure_t"].astype("Int64")
    steps = pd.concat(step_frames, ignore_index=True)
    return episodes, steps, {l: np.concatenate(a) for l, a in acts.items()}


def synthetic_frames(steps: pd.DataFrame, size: int = 32) -> list[bytes]:
    """JPEG frames for the rows of ``steps``: a flat image whose colour encodes the step (for
    the label audit's contact sheets on synthetic shards)."""
    from earlywarn.traces.shard import encode_frame

    out = []
    for t in steps["t"].to_numpy():
        img = np.zeros((size, size, 3), np.uint8)
        img[..., 0] = (7 * int(t)) % 256
        img[size // 4: 3 * size // 4, size // 4: 3 * size // 4, 1] = 200
        out.append(encode_frame(img))
    return out


def write_study(root: str | Path, cfg: Mapping, layers: Sequence[int] = (0, 1, 2), d: int = 16,
                **kw) -> list[Path]:
    """Write one synthetic shard for every (collection, shift, task) of a validated config at
    ``{root}/{policy}/{shift}/task{t}/seed{s}`` (the rollout stage's layout). Returns the paths."""
    policy = cfg["policy"]["backend"]
    out = []
    for name, col in cfg["collections"].items():
        resets = list(range(*col["resets"]))
        for shift in col["shifts"]:
            for task in cfg["env"]["tasks"]:
                path = shard_dir(root, policy, shift, task, col["seed"])
                if (path / "manifest.json").is_file() and path in out:
                    continue
                e, s, a = make_shard(policy, shift, task, col["seed"], resets, layers=layers, d=d, **kw)
                manifest = {"policy": policy, "site": cfg["capture"]["site"], "checkpoint_sha256": "synthetic",
                            "synthetic": True, "created": "1970-01-01T00:00:00+00:00"}
                frames = synthetic_frames(s) if cfg.get("capture", {}).get("frames") else None
                out.append(write_shard(path, e, s, a, manifest, frames=frames))
    return out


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
