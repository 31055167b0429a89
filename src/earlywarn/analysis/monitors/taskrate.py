"""A baseline that knows only the task: its failure rate among the fitting episodes (``taskrate``).

Tasks differ in how often the policy fails, so on tasks seen in fitting a score that only
knows which task it is ranks failed episodes above successful ones without observing anything,
at every step alike (it carries no time). On unseen tasks it is the pooled rate, a constant:
chance by construction. A monitor that does not beat it on seen tasks shows no more than the
task's difficulty (``docs/external.md``, ``EVALUATION.md``'s baselines)."""
from __future__ import annotations

import numpy as np

from earlywarn.analysis.monitors.base import Monitor, register_monitor
from earlywarn.analysis.observations import clock_features


@register_monitor
class TaskRate(Monitor):
    """Score = the share of the fitting episodes of the row's task that failed (each episode
    counts once, whatever its length); a task without fitting episodes reads the share pooled
    over every fitting episode. ``fit_rows = "episodes"``: y = the episode failed, groups =
    episode ids."""

    kind = "taskrate"
    name = "Task failure rate"
    short = "Task rate"
    title = "Task-rate"
    marker = "3"
    color = "#7a7a7a"
    fit_rows = "episodes"
    source = "state"
    sweep = False
    role = "clock"
    reads = "task"

    def _check_X(self, X) -> None:
        pass

    def fit(self, X, y, groups=None) -> "TaskRate":
        """``X`` (n, 2): task id and t of each fitting row; ``y`` (n,) whether its episode failed;
        ``groups`` (n,) its episode id."""
        X = np.asarray(X, np.float64).reshape(-1, 2) if len(y) else np.zeros((0, 2))
        y = np.asarray(y, np.float64)
        self.meta.d, self.meta.n_fit_rows = 2, int(len(y))
        if not len(y):
            self.defined_, self.reason_ = False, "no fitting episode"
            self.tasks_, self.rates_ = np.zeros(0), np.zeros(1)
            return self
        _, first = np.unique(np.asarray(groups), return_index=True)      # one row per episode
        task, failed = X[first, 0], y[first]
        self.meta.n_pos, self.meta.n_neg = int(failed.sum()), int(len(failed) - failed.sum())
        self.tasks_ = np.unique(task)
        self.rates_ = np.array([failed[task == k].mean() for k in self.tasks_] + [failed.mean()])
        self.defined_, self.reason_ = True, ""
        return self

    def features(self, traces, grows):
        return clock_features(traces, grows)

    def _score_block(self, block):
        b = np.asarray(block, np.float64)
        idx = np.full(len(b), len(self.tasks_), np.int64)                 # the pooled rate by default
        for i, k in enumerate(self.tasks_):
            idx[b[:, 0] == k] = i
        return self.rates_[idx]

    def _arrays(self):
        return {"tasks": self.tasks_, "rates": self.rates_}

    def _set_arrays(self, arrays):
        self.tasks_, self.rates_ = arrays["tasks"], arrays["rates"]
