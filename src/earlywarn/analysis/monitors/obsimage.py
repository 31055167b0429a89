"""An observation-only baseline: the logistic probe's recipe on the policy's (shifted) input
image (``obsimage``): an 8 x 8 x 3 downsample plus grey mean, variance and dark-pixel fraction of
the stored frames (:func:`earlywarn.analysis.observations.image_features`)."""
from __future__ import annotations

from earlywarn.analysis.monitors.base import MonitorMeta, register_monitor
from earlywarn.analysis.monitors.logistic import LogisticProbe
from earlywarn.analysis.observations import image_features


@register_monitor
class ImageProbe(LogisticProbe):
    """The logistic probe on the policy's input image (``image_features``: (n, 3·size² + 3):
    the size × size × 3 downsample, grey mean, grey variance, dark-pixel fraction)."""

    kind = "obsimage"
    name = "Input image (logistic)"
    short = "Image"
    title = "Image-probe"
    marker = "D"
    color = "#e09f3e"
    fit_rows = "labelled"
    source = "image"
    sweep = False
    reads = "input image"
    warning_table = False
    role = "observation"
    config_keys = ("fit.logistic_c", "fit.max_iter", "baselines.image.size", "baselines.image.dark")

    def __init__(self, meta: MonitorMeta | None = None, C: float = 1.0, max_iter: int = 1000,
                 size: int = 8, dark: float = 0.1):
        super().__init__(meta, C, max_iter)
        self.size, self.dark = int(size), float(dark)

    @classmethod
    def from_config(cls, meta, cfg):
        im = cfg["baselines"]["image"]
        return cls(meta, C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"], size=im["size"],
                   dark=im["dark"])

    def get_params(self):
        return {**super().get_params(), "size": self.size, "dark": self.dark}

    @classmethod
    def available(cls, traces) -> bool:
        # imported traces never store frames; a rollout shard without them is fitted undefined
        return not any(m.get("trace_kind") == "imported" for m in traces.manifests)

    def features(self, traces, grows):
        return image_features(traces, grows, self.size, self.dark)
