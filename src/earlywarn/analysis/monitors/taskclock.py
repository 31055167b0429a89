"""A clock baseline that knows the task: the prior P(y = 1 | task, t) of the fitting episodes'
labelled steps, smoothed over t (``taskclock``). It reads no observation: whatever it reaches
comes from when failures happen in each task, which a monitor has to beat to show it sees the
failure coming (``shared/study/EVALUATION.md``: a task x time prior beat the study's held-out
probe before these baselines existed)."""
from __future__ import annotations

import numpy as np

from earlywarn.analysis.monitors.base import Monitor, MonitorMeta, register_monitor
from earlywarn.analysis.observations import clock_features


def smoothed_rate(t: np.ndarray, y: np.ndarray, grid: np.ndarray, bandwidth: float) -> np.ndarray:
    """Gaussian-kernel (Nadaraya-Watson) estimate of P(y = 1 | t) at each ``grid`` step, with
    one pseudo-count at the overall rate (so a sparse t is pulled to it, never 0/0)."""
    t = np.asarray(t, np.float64)
    y = np.asarray(y, np.float64)
    base = float(y.mean()) if len(y) else 0.0
    counts = np.bincount(t.astype(np.int64), minlength=len(grid))[:len(grid)].astype(np.float64)
    pos = np.bincount(t.astype(np.int64), weights=y, minlength=len(grid))[:len(grid)]
    h = max(float(bandwidth), 1e-6)
    k = np.exp(-0.5 * ((grid[:, None] - grid[None, :]) / h) ** 2)
    return (k @ pos + base) / (k @ counts + 1.0)


@register_monitor
class TaskClock(Monitor):
    """Score = the fitted P(y = 1 | task, t) (per task a table over t = 0..the longest fitting
    step; later steps read its last entry); a task the fitting rows do not hold reads the prior
    pooled over every fitting task. ``fit_rows = "steps"``: every kept step of the fitting
    episodes with its label (the prior needs the band and the uncapped negatives)."""

    kind = "taskclock"
    name = "Task $\\times$ time prior"
    short = "Task x time"
    title = "Task-time-prior"
    marker = "2"
    color = "#5d5d5d"
    fit_rows = "steps"
    source = "state"
    sweep = False
    role = "clock"
    reads = "task, $t$"
    config_keys = ("baselines.clock.bandwidth",)

    def __init__(self, meta: MonitorMeta | None = None, bandwidth: float = 5.0):
        super().__init__(meta)
        self.bandwidth = float(bandwidth)

    @classmethod
    def from_config(cls, meta, cfg):
        return cls(meta, bandwidth=cfg["baselines"]["clock"]["bandwidth"])

    def get_params(self):
        return {"bandwidth": self.bandwidth}

    def _check_X(self, X) -> None:
        pass

    def fit(self, X, y, groups=None) -> "TaskClock":
        """``X`` (n, 2): task id and t of each fitting step; ``y`` (n,) its label."""
        X = np.asarray(X, np.float64).reshape(-1, 2) if len(y) else np.zeros((0, 2))
        y = np.asarray(y, np.float64)
        self.meta.d, self.meta.n_fit_rows = 2, int(len(y))
        self.meta.n_pos, self.meta.n_neg = int(y.sum()), int(len(y) - y.sum())
        if not len(y) or self.meta.n_pos == 0:
            self.defined_, self.reason_ = False, "no labelled positive step to fit the prior on"
            self.tasks_, self.table_ = np.zeros(0), np.zeros((1, 1))
            return self
        grid = np.arange(int(X[:, 1].max()) + 1, dtype=np.float64)
        tasks = np.unique(X[:, 0])
        rows = [smoothed_rate(X[X[:, 0] == k, 1], y[X[:, 0] == k], grid, self.bandwidth) for k in tasks]
        rows.append(smoothed_rate(X[:, 1], y, grid, self.bandwidth))           # pooled, for other tasks
        self.tasks_, self.table_ = tasks, np.vstack(rows)
        self.defined_, self.reason_ = True, ""
        return self

    def features(self, traces, grows):
        return clock_features(traces, grows)

    def _score_block(self, block):
        b = np.asarray(block, np.float64)
        row = np.full(len(b), len(self.tasks_), np.int64)               # the pooled row by default
        for i, k in enumerate(self.tasks_):
            row[b[:, 0] == k] = i
        t = np.clip(b[:, 1].astype(np.int64), 0, self.table_.shape[1] - 1)
        return self.table_[row, t]

    def _arrays(self):
        return {"tasks": self.tasks_, "table": self.table_}

    def _set_arrays(self, arrays):
        self.tasks_, self.table_ = arrays["tasks"], arrays["table"]
