"""Scene placements: LIBERO's benchmark init states and fresh draws from its placement sampler.

A LIBERO scene starts either from one of the task's 50 **benchmark init states** (flattened
MuJoCo states ``[time, qpos (nq), qvel (nv)]``, loaded with ``set_init_state``) or from a
**fresh placement**: ``env.seed(s); env.reset()`` with no init state loaded, which draws every
object's pose from the task's own placement sampler (the distribution the benchmark states
were drawn from). The policy's demonstrations come from fresh placements so that no
evaluation scene is ever a training scene (issue 13); this module measures "is a scene one of
the benchmark's":

* :func:`benchmark_spacing`: the smallest distance between two benchmark init states of a task
  (their own nearest-neighbour spacing), in the qpos part of the state;
* :func:`nearest_benchmark`: a state's distance to the closest benchmark init state;
* :func:`check_fresh`: raise :class:`PlacementError` unless that distance exceeds the spacing.

Distances are Euclidean over ``qpos`` (joint positions of the robot and the objects' free
joints: metres and quaternion components), the part of the state that makes a scene; the
velocities are zero in every benchmark state and the time is not a scene property.
"""
from __future__ import annotations

import numpy as np

PLACEMENTS = ("benchmark", "fresh")


class PlacementError(ValueError):
    """A fresh placement lies as close to a benchmark init state as the benchmark's own spacing."""


def qpos_part(states, nq: int) -> np.ndarray:
    """The qpos block of flattened MuJoCo states.

    Parameters
    ----------
    states : (n, 1 + nq + nv) or (1 + nq + nv,) array of flattened states
    nq : number of generalised positions of the model

    Returns
    -------
    (n, nq) float64 (a single state gives (1, nq))
    """
    s = np.atleast_2d(np.asarray(states, dtype=np.float64))
    if s.shape[1] < 1 + nq:
        raise PlacementError(f"placement: a state has {s.shape[1]} values, fewer than 1 + nq = {1 + nq}")
    return s[:, 1:1 + nq]


def benchmark_spacing(init_states, nq: int) -> float:
    """Smallest distance between two distinct benchmark init states (qpos), a float > 0."""
    q = qpos_part(init_states, nq)
    if len(q) < 2:
        raise PlacementError("placement: the benchmark spacing needs at least two init states")
    d = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(d.min())


def nearest_benchmark(state, init_states, nq: int) -> tuple[int, float]:
    """``(index, distance)`` of the benchmark init state closest to ``state`` (qpos)."""
    q = qpos_part(state, nq)[0]
    d = np.linalg.norm(qpos_part(init_states, nq) - q, axis=1)
    i = int(np.argmin(d))
    return i, float(d[i])


def check_fresh(state, init_states, nq: int, where: str = "placement", spacing: float | None = None) -> dict:
    """Check that ``state`` neighbours no benchmark init state.

    Returns ``{"nearest": index, "distance": d, "spacing": s}``; raises :class:`PlacementError`
    (one line, naming ``where``) when ``d <= s``: the scene is then as close to a benchmark
    scene as two benchmark scenes are to each other, so it may not stand in for a scene the
    evaluation never uses. ``spacing``: :func:`benchmark_spacing` of ``init_states`` when the
    caller already has it (it checks many draws against one task)."""
    spacing = benchmark_spacing(init_states, nq) if spacing is None else float(spacing)
    i, d = nearest_benchmark(state, init_states, nq)
    if not d > spacing:
        raise PlacementError(
            f"{where}: the sampled scene is {d:.4f} from benchmark init state {i}, not farther than "
            f"the benchmark states' own nearest-neighbour spacing {spacing:.4f}")
    return {"nearest": i, "distance": d, "spacing": spacing}

