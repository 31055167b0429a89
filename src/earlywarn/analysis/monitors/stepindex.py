"""A clock baseline: the step index t itself (``stepindex``), no fitting, no observation.

Labelling the K steps before τ of failed episodes positive makes any score that rises with t
rank them well; this baseline is what a clock alone reaches, the floor an activation monitor
must clear (``shared/study/EVALUATION.md``)."""
from __future__ import annotations

import numpy as np

from earlywarn.analysis.monitors.base import Monitor, register_monitor
from earlywarn.analysis.observations import clock_features


@register_monitor
class StepIndex(Monitor):
    """Score = t. ``fit`` only records the row count (any rows: it learns nothing)."""

    kind = "stepindex"
    name = "Step index $t$"
    short = "Step index"
    title = "Step-index"
    marker = "1"
    color = "#9e9e9e"
    fit_rows = "steps"
    source = "state"
    sweep = False
    role = "clock"
    reads = "$t$"

    def fit(self, X, y, groups=None) -> "StepIndex":
        self.meta.d = 2
        self.meta.n_fit_rows = int(len(y))
        self.defined_, self.reason_ = True, ""
        return self

    def features(self, traces, grows):
        return clock_features(traces, grows)

    def _check_X(self, X) -> None:
        pass

    def _score_block(self, block):
        return np.asarray(block, dtype=np.float64)[:, 1]

    def _arrays(self):
        return {}

    def _set_arrays(self, arrays):
        pass
