"""An observation baseline on an imported source's named step features (``featprobe``): the
logistic probe's recipe on ``feat_<name>`` columns (e.g. ActProbe's action-space features of π0
and π0.5: action norm, chunk change, jerk, gripper, end-effector height and speed). Only traces
that record such features have it (imported ones, ``docs/external.md``)."""
from __future__ import annotations

from earlywarn.analysis.monitors.base import register_monitor
from earlywarn.analysis.monitors.logistic import LogisticProbe
from earlywarn.analysis.observations import step_feature_columns, step_features


@register_monitor
class FeatureProbe(LogisticProbe):
    """The logistic probe on :func:`~earlywarn.analysis.observations.step_features`."""

    kind = "featprobe"
    name = "Step features (logistic)"
    short = "Features"
    title = "Feature-probe"
    marker = "P"
    color = "#d4a017"
    fit_rows = "labelled"
    source = "state"
    sweep = False
    role = "observation"
    reads = "the source's step features"
    warning_table = False

    @classmethod
    def available(cls, traces) -> bool:
        return bool(step_feature_columns(traces))

    def features(self, traces, grows):
        return step_features(traces, grows)
