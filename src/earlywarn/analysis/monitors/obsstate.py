"""An observation-only baseline: the logistic probe's recipe on the robot state plus the time
index (``obsstate``), from the steps' ``eef_*``/``finger_*`` columns
(:func:`earlywarn.analysis.observations.state_features`)."""
from __future__ import annotations

from earlywarn.analysis.monitors.base import MonitorMeta, register_monitor
from earlywarn.analysis.monitors.logistic import LogisticProbe
from earlywarn.analysis.observations import has_columns, state_features
from earlywarn.traces.shard import ROBOT_STATE_COLS


@register_monitor
class StateProbe(LogisticProbe):
    """The logistic probe on the robot state + time index (``state_features``: (n, 10):
    end-effector position and quaternion, two finger joints, ``t / max_steps``)."""

    kind = "obsstate"
    name = "Robot state + time (logistic)"
    short = "State"
    title = "State-probe"
    marker = "v"
    color = "#8d6a9f"
    fit_rows = "labelled"
    source = "state"
    sweep = False
    reads = "robot state, $t$"
    warning_table = False
    role = "observation"
    config_keys = ("fit.logistic_c", "fit.max_iter", "env.max_steps")

    def __init__(self, meta: MonitorMeta | None = None, C: float = 1.0, max_iter: int = 1000,
                 max_steps: int = 520):
        super().__init__(meta, C, max_iter)
        self.max_steps = int(max_steps)

    @classmethod
    def from_config(cls, meta, cfg):
        return cls(meta, C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"],
                   max_steps=cfg["env"]["max_steps"])

    def get_params(self):
        return {**super().get_params(), "max_steps": self.max_steps}

    @classmethod
    def available(cls, traces) -> bool:
        return has_columns(traces, ROBOT_STATE_COLS)

    def features(self, traces, grows):
        return state_features(traces, grows, self.max_steps)
