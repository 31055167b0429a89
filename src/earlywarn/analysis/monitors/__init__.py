"""Every monitor, one file each; this module is the registry.

The interface, the registry and persistence are in :mod:`earlywarn.analysis.monitors.base`
(re-exported here). Each import below is a monitor's registry entry: importing its file runs its
:func:`~earlywarn.analysis.monitors.base.register_monitor`, and the import order is the order of
the tables and figures. A new monitor is one file in this package and one line here.
"""
from earlywarn.analysis.monitors.base import (CHUNK, FIT_ROWS, MONITORS, ROLES, SOURCES, SUB, Monitor,  # noqa: F401
                                              MonitorError, MonitorMeta, _blocks, _codes, _matvec,
                                              baseline_layers, find, load_monitors, register_monitor,
                                              save_monitors, supervision, sweep_kinds)

# the registry entries, in table order
from earlywarn.analysis.monitors import direction, logistic  # noqa: E402  (the study's monitors)
from earlywarn.analysis.monitors import obsstate, obsimage, safemlp, taufree  # noqa: E402  (baselines)
from earlywarn.analysis.monitors import featprobe  # noqa: E402  (imported sources' step features)
from earlywarn.analysis.monitors import stepindex, taskclock, taskrate, velocity, action  # noqa: E402  (clock and cheap baselines)
from earlywarn.analysis.monitors import eplength  # noqa: E402  (a diagnostic: what whole-episode protocols leak)

from earlywarn.analysis.monitors.action import ActionProbe  # noqa: E402,F401
from earlywarn.analysis.monitors.direction import MeanDirection  # noqa: E402,F401
from earlywarn.analysis.monitors.eplength import EpisodeLength  # noqa: E402,F401
from earlywarn.analysis.monitors.featprobe import FeatureProbe  # noqa: E402,F401
from earlywarn.analysis.monitors.logistic import LogisticProbe  # noqa: E402,F401
from earlywarn.analysis.monitors.obsimage import ImageProbe  # noqa: E402,F401
from earlywarn.analysis.monitors.obsstate import StateProbe  # noqa: E402,F401
from earlywarn.analysis.monitors.safemlp import SafeMLP  # noqa: E402,F401
from earlywarn.analysis.monitors.stepindex import StepIndex  # noqa: E402,F401
from earlywarn.analysis.monitors.taskclock import TaskClock  # noqa: E402,F401
from earlywarn.analysis.monitors.taskrate import TaskRate  # noqa: E402,F401
from earlywarn.analysis.monitors.taufree import TauFree  # noqa: E402,F401
from earlywarn.analysis.monitors.velocity import VelocityProbe  # noqa: E402,F401
