"""A cheap observation baseline: the robot's recent motion (``velocity``). The logistic probe's
recipe on how far the end effector and the fingers moved over the last 1, 5 and 10 steps
(:func:`earlywarn.analysis.observations.velocity_features`): a robot that slows down or stops
is what the study's stall detector calls a failure, so this is what a monitor of motion alone
reaches."""
from __future__ import annotations

from earlywarn.analysis.monitors.base import MonitorMeta, register_monitor
from earlywarn.analysis.monitors.logistic import LogisticProbe
from earlywarn.analysis.observations import has_columns, velocity_features
from earlywarn.traces.shard import ROBOT_STATE_COLS


@register_monitor
class VelocityProbe(LogisticProbe):
    """The logistic probe on :func:`velocity_features` (``baselines.velocity.lags``)."""

    kind = "velocity"
    name = "Robot motion (logistic)"
    short = "Motion"
    title = "Motion-probe"
    marker = "<"
    color = "#a0522d"
    fit_rows = "labelled"
    source = "state"
    sweep = False
    role = "observation"
    reads = "robot motion"
    warning_table = False
    config_keys = ("fit.logistic_c", "fit.max_iter", "baselines.velocity.lags")

    def __init__(self, meta: MonitorMeta | None = None, C: float = 1.0, max_iter: int = 1000, lags=(1, 5, 10)):
        super().__init__(meta, C, max_iter)
        self.lags = tuple(int(k) for k in lags)

    @classmethod
    def from_config(cls, meta, cfg):
        return cls(meta, C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"],
                   lags=cfg["baselines"]["velocity"]["lags"])

    def get_params(self):
        return {**super().get_params(), "lags": list(self.lags)}

    @classmethod
    def available(cls, traces) -> bool:
        return has_columns(traces, ROBOT_STATE_COLS)

    def features(self, traces, grows):
        return velocity_features(traces, grows, self.lags)
