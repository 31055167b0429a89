"""A cheap baseline on the policy's output: its action (``action``). The logistic probe's recipe
on the 7-d action the policy emitted at each step (before any online response): what the
policy says, without its internals."""
from __future__ import annotations

from earlywarn.analysis.monitors.base import register_monitor
from earlywarn.analysis.monitors.logistic import LogisticProbe
from earlywarn.analysis.observations import has_columns, action_features
from earlywarn.traces.shard import ACTION_COLS


@register_monitor
class ActionProbe(LogisticProbe):
    """The logistic probe on :func:`action_features` (the 7 action dimensions)."""

    kind = "action"
    name = "Policy action (logistic)"
    short = "Action"
    title = "Action-probe"
    marker = ">"
    color = "#3d5a80"
    fit_rows = "labelled"
    source = "state"
    sweep = False
    role = "observation"
    reads = "policy action"
    warning_table = False

    @classmethod
    def available(cls, traces) -> bool:
        return has_columns(traces, ACTION_COLS)

    def features(self, traces, grows):
        return action_features(traces, grows)
