"""The study's logistic probe (``logistic``)."""
from __future__ import annotations

import numpy as np
from scipy.special import expit

from earlywarn.analysis.monitors.base import SUB, Monitor, MonitorMeta, _matvec, register_monitor


@register_monitor
class LogisticProbe(Monitor):
    """Standardise on the fitting subset, L2 logistic regression (C, balanced classes, lbfgs);
    score = sigmoid. Fitted on the capped fitting subset only."""

    kind = "logistic"
    name = "Logistic probe"
    short = "Logistic"
    title = "Logistic-probe"
    marker = "s"
    color = "#d1495b"
    fit_rows = "labelled"
    config_keys = ("fit.logistic_c", "fit.max_iter")
    warning_table = True

    def __init__(self, meta: MonitorMeta | None = None, C: float = 1.0, max_iter: int = 1000):
        super().__init__(meta)
        self.C, self.max_iter = float(C), int(max_iter)

    @classmethod
    def from_config(cls, meta, cfg):
        return cls(meta, C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"])

    def get_params(self):
        return {"C": self.C, "max_iter": self.max_iter}

    def fit(self, X, y, groups=None) -> "LogisticProbe":
        """``X`` (n, d) fitting rows (an array is copied; trace rows are gathered once, as
        float32, and standardised in place), ``y`` (n,) in {0, 1}; ``groups`` unused."""
        from sklearn.linear_model import LogisticRegression

        y = np.asarray(y).astype(int)
        self.meta.d = int(X.shape[1])
        self.meta.n_fit_rows, self.meta.n_pos = int(len(y)), int(y.sum())
        self.meta.n_neg = int(len(y) - y.sum())
        if self.meta.n_pos == 0 or self.meta.n_neg == 0:
            self.defined_ = False
            self.reason_ = f"needs both classes (got {self.meta.n_pos} positive, {self.meta.n_neg} negative rows)"
            self.mean_ = self.scale_ = self.coef_ = np.full(self.meta.d, np.nan)
            self.intercept_ = np.nan
            return self
        X = np.asarray(X, dtype=np.float32) if hasattr(X, "iter_blocks") else np.array(X, dtype=np.float32)
        # two-pass mean/variance in float64 over row chunks: temporaries are SUB x d, never n x d
        mean = np.zeros(X.shape[1])
        for i in range(0, X.shape[0], SUB):
            mean += X[i:i + SUB].sum(0, dtype=np.float64)
        mean /= X.shape[0]
        var = np.zeros(X.shape[1])
        for i in range(0, X.shape[0], SUB):
            var += ((X[i:i + SUB] - mean) ** 2).sum(0)
        scale = np.sqrt(var / X.shape[0])
        scale[scale == 0] = 1.0
        m32, s32 = mean.astype(np.float32), scale.astype(np.float32)
        for i in range(0, X.shape[0], SUB):         # standardise in place (float32)
            X[i:i + SUB] -= m32
            X[i:i + SUB] /= s32
        clf = LogisticRegression(C=self.C, class_weight="balanced", max_iter=self.max_iter,
                                 solver="lbfgs")
        clf.fit(X, y)
        self.mean_, self.scale_ = mean, scale
        self.coef_ = clf.coef_.ravel().astype(np.float64)
        self.intercept_ = float(clf.intercept_[0])
        self.n_iter_ = int(np.max(clf.n_iter_))
        self.defined_, self.reason_ = True, ""
        return self

    def decision_function(self, X) -> np.ndarray:
        """``w·(x − mean)/scale + b`` of raw rows ``X`` (n, d), float64, in row sub-blocks."""
        w = self.coef_ / self.scale_
        b = self.intercept_ - float(self.mean_ @ w)
        return _matvec(X, w) + b

    def _score_block(self, block):
        return expit(self.decision_function(block))

    def _arrays(self):
        return {"mean": self.mean_, "scale": self.scale_, "coef": self.coef_,
                "intercept": np.array([self.intercept_])}

    def _set_arrays(self, arrays):
        self.mean_, self.scale_, self.coef_ = arrays["mean"], arrays["scale"], arrays["coef"]
        self.intercept_ = float(arrays["intercept"][0])
