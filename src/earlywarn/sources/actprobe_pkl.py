"""Source format ``actprobe_pkl``: ActProbe's released probe data (π0.5 in RoboCasa).

Layout (the released repository's ``benchmarks/pi05_robocasa/data/``; ``source.path`` names that
folder): ``probe_data/<Task>.pkl``, each a pickle of a list of episodes, each a dict with
``episode_id``, ``success`` (bool), ``length``, ``hidden_states`` (float, ``(length, d)``: the
policy's hidden state at every step, SAFE's detectors' input), ``probe_features_10``
(``(length, 10)`` action-space features, in the order of :data:`FEATURES`), ``task_name``,
``instruction``, ``seed`` (and ``probe_features_3``, ``task_emb``, which are not imported).
Tasks are numbered in the sorted order of their file names. Read with the restricted unpickler
(:mod:`earlywarn.sources.unpickle`): a file naming any global but numpy's array reconstruction
and builtins' data types stops the import. No failure time is given: outcome only.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from earlywarn.sources.base import SourceEpisode, SourceError, need_dir, register_source
from earlywarn.sources.unpickle import load_pickle

#: the names of probe_features_10's columns (the released loader's order)
FEATURES = ("action_norm", "gripper_oscillation", "denoising_curvature", "eef_z", "chunk_mse", "action_jerk",
            "gripper_qpos_mean", "eef_z_vel", "eef_speed_3d", "gripper_qpos_vel")
SITE = "hidden_state"


def files(path: Path) -> list[Path]:
    d = need_dir(Path(path) / "probe_data", "actprobe_pkl: <path>/probe_data/<Task>.pkl")
    out = sorted(p for p in d.iterdir() if p.suffix == ".pkl")
    if not out:
        raise SourceError(f"source: {d} holds no <Task>.pkl file (actprobe_pkl)")
    return out


def _array(ep: dict, key: str, where: str, ncols: int | None = None) -> np.ndarray:
    a = ep.get(key)
    if not isinstance(a, np.ndarray) or a.ndim != 2 or (ncols is not None and a.shape[1] != ncols):
        shape = getattr(a, "shape", type(a).__name__)
        raise SourceError(f"source: {where}: {key} is {shape}, not a (steps, {ncols or 'd'}) array")
    if not np.issubdtype(a.dtype, np.number):
        raise SourceError(f"source: {where}: {key} has dtype {a.dtype}, not a number")
    return a


def read(path: Path) -> Iterator[SourceEpisode]:
    for task_id, f in enumerate(files(path)):
        eps = load_pickle(f)
        if not isinstance(eps, list):
            raise SourceError(f"source: {f} holds a {type(eps).__name__}, not a list of episodes")
        for i, ep in enumerate(eps):
            if not isinstance(ep, dict):
                raise SourceError(f"source: {f}: item {i} is a {type(ep).__name__}, not an episode dict")
            missing = [k for k in ("episode_id", "success", "length", "hidden_states", "probe_features_10") if k not in ep]
            if missing:
                raise SourceError(f"source: {f}: item {i} has no {missing[0]!r}")
            eid = str(ep["episode_id"])
            where = f"{f}: episode {eid!r}"
            if not isinstance(ep["success"], (bool, np.bool_)):
                raise SourceError(f"source: {where}: success = {ep['success']!r} is not a bool")
            hs = _array(ep, "hidden_states", where)
            pf = _array(ep, "probe_features_10", where, len(FEATURES))
            if len(pf) != len(hs):
                raise SourceError(f"source: {where}: probe_features_10 has {len(pf)} steps, hidden_states {len(hs)}")
            yield SourceEpisode(file=f, task=str(ep.get("task_name") or f.stem), task_id=task_id, source_id=eid,
                                success=bool(ep["success"]), length=int(ep["length"]),
                                features={n: pf[:, j] for j, n in enumerate(FEATURES)}, hidden={SITE: hs},
                                instruction=str(ep.get("instruction", "")), seed=int(ep.get("seed", 0)))


register_source("actprobe_pkl", files, read, "ActProbe's probe_data/<Task>.pkl (pi0.5 in RoboCasa): per-step "
                "hidden states and action-space features, outcome only; read with the restricted unpickler")
