"""The study's mean-direction monitor (``direction``)."""
from __future__ import annotations

import numpy as np

from earlywarn.analysis.monitors.base import Monitor, MonitorError, _blocks, _codes, _matvec, register_monitor


@register_monitor
class MeanDirection(Monitor):
    """Unit vector between failed and successful episode means; score = signed projection.

    Each episode is first averaged over its (non-post-failure) steps, so long episodes do not
    weigh more; ``direction_ = (mean_fail − mean_succ) / ||·||``.
    """

    kind = "direction"
    name = "Mean direction"
    short = "Direction"
    title = "Direction-monitor"
    marker = "o"
    color = "#1b6ca8"
    fit_rows = "episodes"
    warning_table = True

    def fit(self, X, y, groups=None) -> "MeanDirection":
        """``X`` (n, d); ``y`` (n,) 1 iff the row's episode failed; ``groups`` (n,) episode
        ids. Rows are read in chunks (per-episode float64 sums, never a float64 copy of X)."""
        if groups is None:
            raise MonitorError("monitor: direction needs groups (the episode id of every row)")
        failed = np.asarray(y).astype(bool)
        codes, uniq = _codes(groups)
        sums = None
        self.meta.d = int(X.shape[1])
        for pos, block in _blocks(X):
            if sums is None:
                sums = np.zeros((len(uniq), block.shape[1]))
            c = codes[pos]
            if np.any(c[1:] < c[:-1]):
                o = np.argsort(c, kind="stable")
                c, block = c[o], block[o]
            starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
            ends = np.r_[starts[1:], len(c)]
            for a, b in zip(starts, ends):
                sums[c[a]] += block[a:b].sum(0, dtype=np.float64)
        counts = np.bincount(codes, minlength=len(uniq))
        ep_failed = np.zeros(len(uniq), bool)
        ep_failed[codes] = failed
        if sums is None:
            self.defined_, self.reason_ = False, "no fitting rows"
            self.direction_ = np.full(self.meta.d, np.nan)
            return self
        means = sums / np.maximum(counts, 1)[:, None]
        nf, ns = int(ep_failed.sum()), int((~ep_failed).sum())
        self.meta.n_pos, self.meta.n_neg, self.meta.n_fit_rows = nf, ns, int(counts.sum())
        if nf == 0 or ns == 0:
            self.defined_ = False
            self.reason_ = f"needs failed and successful episodes (got {nf} failed, {ns} successful)"
            self.direction_ = np.full(means.shape[1], np.nan)
            return self
        diff = means[ep_failed].mean(0) - means[~ep_failed].mean(0)
        norm = float(np.linalg.norm(diff))
        if not norm > 0:
            self.defined_, self.reason_ = False, "failed and successful means coincide"
            self.direction_ = np.full(means.shape[1], np.nan)
            return self
        self.direction_ = diff / norm
        self.defined_, self.reason_ = True, ""
        return self

    def _score_block(self, block):
        return _matvec(block, self.direction_)

    def _arrays(self):
        return {"direction": np.asarray(self.direction_, np.float64)}

    def _set_arrays(self, arrays):
        self.direction_ = arrays["direction"]
