"""Observation-only features: what a monitor can read without the policy's activations.

Feature sources of the trace, each a function of global rows ``grows`` of a
:class:`~earlywarn.traces.traceset.TraceSet`:

* ``state`` (:func:`state_features`): the robot state the policy saw at each step
  (``steps.parquet``'s :data:`~earlywarn.traces.shard.ROBOT_STATE_COLS`: end-effector position,
  orientation quaternion, two finger joints) plus the time index ``t / max_steps``; from the
  same table, the clock (:func:`clock_features`: task and step index), the robot's recent
  motion (:func:`velocity_features`), the policy's own action output (:func:`action_features`),
  an imported source's named step features (:func:`step_features`) and the episode's full
  length (:func:`episode_lengths`, a diagnostic of what whole-episode protocols leak);
* ``image`` (:func:`image_features`): the policy's input image as it saw it (after the shift),
  decoded from the shard's ``frames.parquet`` (stored when ``capture.frames`` is true),
  downsampled to ``size × size × 3`` (box filter, pixel values in [0, 1]) plus three simple
  statistics of the full-resolution image: mean and variance of the grey level and the
  fraction of dark pixels (grey level below ``dark``).

A trace that lacks the source (no state columns, or no frames) raises
:class:`FeaturesUnavailable`: the monitor that needs it is then undefined (its scores NaN).
"""
from __future__ import annotations

import numpy as np

from earlywarn.traces.shard import ROBOT_STATE_COLS

#: grey level = the ITU-R 601 luma of RGB in [0, 1]
LUMA = np.array([0.299, 0.587, 0.114])


class FeaturesUnavailable(ValueError):
    """The traces do not record the observation a feature source reads."""


def state_names() -> list[str]:
    """Names of the :func:`state_features` columns."""
    return list(ROBOT_STATE_COLS) + ["t_frac"]


def state_features(traces, grows: np.ndarray, max_steps: int) -> np.ndarray:
    """Robot state + time index of global rows ``grows`` → (len(grows), 10) float64.

    Parameters
    ----------
    traces : :class:`~earlywarn.traces.traceset.TraceSet`.
    grows : (n,) global rows.
    max_steps : the episode step limit (``env.max_steps``): the time index is ``t / max_steps``.
    """
    st = traces.steps
    missing = [c for c in ROBOT_STATE_COLS if c not in st.columns]
    if missing:
        raise FeaturesUnavailable(f"the traces record no robot state (steps.parquet lacks {missing[0]}; "
                                  "trace version 1)")
    by = st.set_index("grow")
    sub = by.reindex(np.asarray(grows, dtype=np.int64))
    X = sub[ROBOT_STATE_COLS].to_numpy(np.float64)
    if not np.isfinite(X).all():
        raise FeaturesUnavailable("the robot state is missing (NaN) at some steps")
    t = sub["t"].to_numpy(np.float64) / float(max_steps)
    return np.column_stack([X, t])


def _steps_at(traces, grows: np.ndarray):
    return traces.steps.set_index("grow").reindex(np.asarray(grows, dtype=np.int64))


def clock_features(traces, grows: np.ndarray) -> np.ndarray:
    """(len(grows), 2) float64: the task id and the step index t of each row (a clock)."""
    sub = _steps_at(traces, grows)
    task = traces.episodes.set_index("episode_id")["task_id"].reindex(sub["episode_id"]).to_numpy(np.float64)
    return np.column_stack([task, sub["t"].to_numpy(np.float64)])


#: the steps.parquet prefix of an imported source's named step features (earlywarn.sources.importer)
FEATURE_PREFIX = "feat_"


def step_feature_columns(traces) -> list[str]:
    """The steps table's named step features (``feat_<name>`` columns of imported traces), in order."""
    return [c for c in traces.steps.columns if str(c).startswith(FEATURE_PREFIX)]


def step_features(traces, grows: np.ndarray) -> np.ndarray:
    """The source's named step features at global rows ``grows`` → (len(grows), F) float64
    (imported traces: e.g. ActProbe's action-space features)."""
    cols = step_feature_columns(traces)
    if not cols:
        raise FeaturesUnavailable("the traces record no named step features (no feat_<name> column)")
    X = _steps_at(traces, grows)[cols].to_numpy(np.float64)
    if not np.isfinite(X).all():
        raise FeaturesUnavailable("a step feature is missing (NaN) at some steps")
    return X


def episode_lengths(traces, grows: np.ndarray) -> np.ndarray:
    """(len(grows), 3) float64: the task id, the step index t and the whole episode's length
    ``n_steps`` of each row (the length is known only once the episode has ended)."""
    sub = _steps_at(traces, grows)
    e = traces.episodes.set_index("episode_id").reindex(sub["episode_id"])
    return np.column_stack([e["task_id"].to_numpy(np.float64), sub["t"].to_numpy(np.float64),
                            e["n_steps"].to_numpy(np.float64)])


def velocity_names(lags) -> list[str]:
    return [f"{what}_lag{k}" for k in lags for what in ("eef_move", "finger_move")]


def velocity_features(traces, grows: np.ndarray, lags=(1, 5, 10)) -> np.ndarray:
    """The robot's recent motion at each row → (len(grows), 2·len(lags)) float64: for each lag k,
    how far the end effector moved (m) and how much the fingers moved (m, the sum over both
    joints) between step max(t − k, 0) and t of the same episode (what the robot saw before
    acting: causal)."""
    st = traces.steps
    missing = [c for c in ROBOT_STATE_COLS if c not in st.columns]
    if missing:
        raise FeaturesUnavailable(f"the traces record no robot state (steps.parquet lacks {missing[0]})")
    order = st.sort_values(["shard", "episode_id", "t"], kind="stable")
    eef = order[["eef_x", "eef_y", "eef_z"]].to_numpy(np.float64)
    fin = order[["finger_0", "finger_1"]].to_numpy(np.float64)
    start = order.groupby(["shard", "episode_id"], sort=False).cumcount().to_numpy()
    cols = []
    idx = np.arange(len(order))
    for k in lags:
        prev = idx - np.minimum(start, int(k))
        cols += [np.linalg.norm(eef - eef[prev], axis=1), np.abs(fin - fin[prev]).sum(axis=1)]
    F = np.column_stack(cols) if cols else np.zeros((len(order), 0))
    at = np.empty(int(st["grow"].max()) + 1 if len(st) else 0, np.int64)
    at[order["grow"].to_numpy(np.int64)] = np.arange(len(order))
    out = F[at[np.asarray(grows, dtype=np.int64)]]
    if not np.isfinite(out).all():
        raise FeaturesUnavailable("the robot state is missing (NaN) at some steps")
    return out


def has_columns(traces, cols) -> bool:
    """Whether the traces' steps table has every column of ``cols``."""
    return all(c in traces.steps.columns for c in cols)


def action_features(traces, grows: np.ndarray) -> np.ndarray:
    """The policy's action output (``action_0..action_6``, before any online response) at each
    row → (len(grows), 7) float64."""
    from earlywarn.traces.shard import ACTION_COLS

    if not has_columns(traces, ACTION_COLS):
        raise FeaturesUnavailable("the traces record no policy action (steps.parquet lacks action_0)")
    X = _steps_at(traces, grows)[ACTION_COLS].to_numpy(np.float64)
    if not np.isfinite(X).all():
        raise FeaturesUnavailable("the policy's action is missing (NaN) at some steps")
    return X


def image_names(size: int) -> list[str]:
    """Names of the :func:`image_features` columns."""
    px = [f"px_{c}_{i}_{j}" for i in range(size) for j in range(size) for c in "rgb"]
    return px + ["grey_mean", "grey_var", "dark_frac"]


def frame_features(img: np.ndarray, size: int = 8, dark: float = 0.1) -> np.ndarray:
    """One image (S, S, 3) uint8 → (3·size² + 3,) float64: the ``size × size × 3`` box-filter
    downsample (row-major, channels last, values in [0, 1]), then the grey level's mean and
    variance and the fraction of pixels darker than ``dark`` (full resolution)."""
    x = np.asarray(img, dtype=np.float32)
    S = x.shape[0]
    if x.ndim != 3 or x.shape[1] != S or x.shape[2] != 3:
        raise ValueError(f"observations: expected a square (S, S, 3) image, got {x.shape}")
    if S % size == 0:
        k = S // size                                         # two one-axis sums: much faster than mean((1, 3))
        small = x.reshape(size, k, size, k, 3).sum(axis=1).sum(axis=2).astype(np.float64) / (k * k)
    else:
        edges = np.linspace(0, S, size + 1).round().astype(int)
        small = np.empty((size, size, 3))
        for i in range(size):
            for j in range(size):
                small[i, j] = x[edges[i]:edges[i + 1], edges[j]:edges[j + 1]].mean(axis=(0, 1), dtype=np.float64)
    small /= 255.0
    grey = (x @ LUMA.astype(np.float32)) / np.float32(255.0)
    gm = float(grey.mean(dtype=np.float64))
    gv = float(((grey - gm) ** 2).mean(dtype=np.float64))
    return np.concatenate([small.ravel(), [gm, gv, float((grey < dark).mean())]])


def image_features(traces, grows: np.ndarray, size: int = 8, dark: float = 0.1) -> np.ndarray:
    """Image features (:func:`frame_features`) of global rows ``grows`` → (len(grows), 3·size² + 3)
    float64, decoding each shard's frames once (their checksum verified against the manifest)."""
    from earlywarn.traces.shard import read_shard

    grows = np.asarray(grows, dtype=np.int64)
    out = np.empty((len(grows), 3 * size * size + 3))
    if not len(grows):
        return out
    shard_of = np.searchsorted(traces.offsets, grows, side="right") - 1
    for s in np.unique(shard_of):
        sh = read_shard(traces.paths[int(s)], verify=False)
        if not sh.has_frames:
            raise FeaturesUnavailable(f"{traces.paths[int(s)]} stores no frames (collected with capture.frames false)")
        pos = np.flatnonzero(shard_of == s)
        local = grows[pos] - traces.offsets[int(s)]
        uniq, inv = np.unique(local, return_inverse=True)
        feats = np.stack([frame_features(img, size, dark) for img in sh.frames(uniq)])
        out[pos] = feats[inv]
    return out
