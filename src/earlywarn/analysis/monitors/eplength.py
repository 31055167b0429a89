"""A diagnostic, not a monitor: the episode's full length (``eplength``).

Failed rollouts run to the step limit while successful ones stop when the goal holds, so the
length of the whole episode separates them nearly perfectly, and no monitor can know it while
the episode runs. Its row shows what a protocol that reads whole episodes (a score's maximum
over the full episode, ActProbe's "length-leaking" variant) lets through; it is never a
baseline a monitor is compared with (role ``diagnostic``)."""
from __future__ import annotations

import numpy as np

from earlywarn.analysis.monitors.base import Monitor, register_monitor
from earlywarn.analysis.observations import episode_lengths


@register_monitor
class EpisodeLength(Monitor):
    """Score = the row's episode's ``n_steps`` (the same at every step). Learns nothing."""

    kind = "eplength"
    name = "Full-episode length (diagnostic)"
    short = "Length"
    title = "Episode-length"
    marker = "4"
    color = "#b0b0b0"
    fit_rows = "episodes"
    source = "state"
    sweep = False
    role = "diagnostic"
    reads = "the whole episode's length"

    def _check_X(self, X) -> None:
        pass

    def fit(self, X, y, groups=None) -> "EpisodeLength":
        self.meta.d, self.meta.n_fit_rows = 3, int(len(y))
        self.defined_, self.reason_ = True, ""
        return self

    def features(self, traces, grows):
        return episode_lengths(traces, grows)

    def _score_block(self, block):
        return np.asarray(block, dtype=np.float64)[:, 2]

    def _arrays(self):
        return {}

    def _set_arrays(self, arrays):
        pass
