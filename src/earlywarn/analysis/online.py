"""Warnings during a rollout: the live monitor + controller, and summaries of such rollouts.

:class:`OnlineWarnings` scores each step's captured activations with a fitted monitor and
drives the :class:`~earlywarn.analysis.warnings.WarningController` (config ``warnings.online``);
the rollout stage records ``warning_active`` and applies the response. :func:`online_table`
(the ``online`` stage) summarises shards collected that way, one row per (response, monitor,
layer): ranking metrics of the online monitor on failed episodes' labelled steps, and onsets,
active %, lead time and false alarms from the recorded warnings.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.detectors import DetectorParams, failure_times
from earlywarn.analysis.evaluate import binary_metrics
from earlywarn.analysis.labels import label_steps
from earlywarn.analysis.monitors import find, load_monitors
from earlywarn.analysis.warnings import WarningController, replay_frame, summarize

#: responses to an active warning and their display names (none: record only); the registry the
#: schema's response keys, the rollout's response rule and the warning tables' rows read
RESPONSES = {"none": "None", "noop": "No-op", "hold_last": "Hold last", "abort": "Abort"}


class OnlineWarnings:
    """Scores each step with a fitted monitor and drives the warning controller.

    Parameters
    ----------
    monitor : a fitted :class:`~earlywarn.analysis.monitors.Monitor`.
    controller : a :class:`~earlywarn.analysis.warnings.WarningController`.
    slot : row of the monitor's layer in the captured (n_layers, d) activations.
    response : none | noop | hold_last | abort.
    """

    def __init__(self, monitor, controller, slot: int, response: str, layer: int | None = None):
        if response not in RESPONSES:
            raise ValueError(f"warnings.online.response = {response!r} is not allowed "
                             f"(allowed values: {', '.join(RESPONSES)})")
        self.monitor, self.controller, self.slot = monitor, controller, int(slot)
        self.response, self.layer = response, layer

    @classmethod
    def from_config(cls, cfg: Mapping, layers: Sequence[int]) -> Optional["OnlineWarnings"]:
        """From ``warnings.online`` (None when it is off); errors name the key."""
        from earlywarn.config import ConfigError

        w = cfg.get("warnings", {})
        ow = w.get("online") or {}
        if not ow.get("enabled"):
            return None
        for key in ("monitors", "layer") + (() if ow.get("threshold_file") else ("threshold",)):
            if ow.get(key) is None:
                raise ConfigError(f"config: warnings.online.{key} is null but warnings.online.enabled "
                                  f"is true (set it: monitors = a monitors .npz, layer = a captured "
                                  f"layer, threshold = a number or threshold_file = a warnings table)")
        from earlywarn.analysis.monitors import MONITORS

        if ow.get("kind") in MONITORS and MONITORS[ow["kind"]].source != "layer":
            raise ConfigError(f"config: warnings.online.kind = {ow['kind']!r} reads no activations (source "
                              f"{MONITORS[ow['kind']].source!r}); the online monitor scores a captured layer "
                              f"(allowed values: {', '.join(k for k in MONITORS if MONITORS[k].source == 'layer')})")
        layers = list(layers)
        layer = max(layers) if ow["layer"] == "deepest" else int(ow["layer"])
        if layer not in layers:
            raise ConfigError(f"config: warnings.online.layer = {layer} is not captured "
                              f"(allowed values: {', '.join(map(str, layers))})")
        if not Path(ow["monitors"]).is_file():
            raise ConfigError(f"config: warnings.online.monitors = {ow['monitors']!r} is not a file")
        mon = find(load_monitors(ow["monitors"]), ow["kind"], layer)
        threshold = ow.get("threshold")
        if ow.get("threshold_file"):
            threshold = calibrated_threshold(ow["threshold_file"], ow["kind"], layer)
        ctl = WarningController(float(threshold), consecutive=w.get("consecutive", 2),
                                active_steps=w.get("active_steps", 3), cooldown=w.get("cooldown", 5))
        return cls(mon, ctl, layers.index(layer), ow["response"], layer)

    def reset(self) -> None:
        self.controller.reset()

    def step(self, acts: np.ndarray) -> tuple[bool, bool, float]:
        """(n_layers, d) activations of one step → (active, onset, score)."""
        x = np.asarray(acts[self.slot], dtype=np.float32)[None]
        score = float(np.asarray(self.monitor.score(x)).reshape(-1)[0])
        active, onset = self.controller.step(score)
        return bool(active), bool(onset), score

    def describe(self) -> dict:
        """Manifest record: which monitor ran, at which layer and threshold, with what response."""
        return {"response": self.response, "layer": self.layer,
                "threshold": float(getattr(self.controller, "threshold", float("nan"))),
                "kind": getattr(self.monitor, "kind", None), "descriptive": self.response == "abort"}


def calibrated_threshold(path, kind: str, layer: int, fold: str = "all") -> float:
    """The threshold the warnings stage calibrated for monitor ``kind`` at ``layer`` (its row of
    ``fold``, calibrate partition, clean shift) in the warnings table ``path``. Raises
    :class:`~earlywarn.config.ConfigError` naming the file when there is none or it is not finite."""
    from earlywarn.config import ConfigError

    if not Path(path).is_file():
        raise ConfigError(f"config: warnings.online.threshold_file = {str(path)!r} is not a file")
    t = pd.read_parquet(path)
    r = t[(t["fold"] == fold) & (t["monitor"] == kind) & (t["layer"] == int(layer)) & (t["partition"] == "calibrate")]
    if r.empty or not np.isfinite(float(r["threshold"].iloc[0])):
        raise ConfigError(f"config: warnings.online.threshold_file = {str(path)!r} has no finite threshold "
                          f"for monitor {kind} layer {layer} fold {fold}")
    return float(r["threshold"].iloc[0])


def online_summary(frame: pd.DataFrame, score: str, K: int, window_factor: float = 3) -> dict:
    """Summary of online-response rollouts (``warning_active`` recorded by the controller that
    ran during the rollout): AUROC/AUPRC of ``score`` on failed episodes' labelled steps plus
    onsets, active %, lead time and false alarms from the recorded warnings."""
    fail = ~frame["success"].astype(bool)
    if "role" in frame.columns:                      # censored (aborted, no τ): no labels
        fail &= frame["role"] != "censored"
    fail = frame[fail]
    m = binary_metrics(fail["y"].to_numpy(), fail[score].to_numpy()) if len(fail) else {
        "auroc": np.nan, "auprc": np.nan, "prevalence": np.nan}
    out = replay_frame(frame, score, np.nan, float(window_factor) * int(K), active_col="warning_active")
    return {"auroc": m["auroc"], "auprc": m["auprc"], "prevalence": m["prevalence"], **summarize(out)}


def online_monitor(manifest: Mapping) -> tuple[str, int] | None:
    """(kind, layer) of the monitor that ran online in a shard, from its manifest (None if none)."""
    om = manifest.get("online_warnings") or manifest.get("online_monitor")
    if not om or om.get("layer") is None or not om.get("kind"):
        return None
    return str(om["kind"]), int(om["layer"])


def online_table(traces_of, shard_paths: Mapping[str, Sequence[str]], monitors_path: str | None, K: int,
                 band_factor: float, window_factor: float, detectors=None, tau: str = "onset") -> pd.DataFrame:
    """One row per (response, monitor, layer, shift) of online-response rollouts.

    ``shard_paths`` = {response: [shard dirs]} (config ``warnings.online_shards``);
    ``traces_of(paths)`` builds a :class:`~earlywarn.traces.traceset.TraceSet`; the failure
    times come from the label stage's detectors (``detectors``: their
    :class:`~earlywarn.analysis.detectors.DetectorParams`, ``tau``: ``labels.tau``). A shard whose
    manifest names no online monitor, or whose steps lack ``warning_active``, is skipped.
    AUROC/AUPRC come from the monitor of that kind and layer (fold ``all``) in ``monitors_path``
    scoring the shard's activations.
    """
    rows = []
    if not shard_paths or not monitors_path:
        return pd.DataFrame(rows)
    mons = load_monitors(monitors_path)
    for resp, paths in shard_paths.items():
        groups: dict = {}
        for p in paths:
            ts = traces_of([p])
            om = online_monitor(ts.manifests[0])
            if om is None or "warning_active" not in ts.steps.columns:
                continue
            shift = str(ts.episodes["shift"].iloc[0]) if len(ts.episodes) else ""
            groups.setdefault((*om, shift), []).append(p)
        for (kind, layer, shift), ps in groups.items():
            ts = traces_of(ps)
            ts.verify_layer(layer)                  # the activations it scores match their checksums
            st = ts.steps.copy()
            eps = failure_times(ts, detectors or DetectorParams(), tau)
            lab = label_steps(eps, st, K, band_factor, tau=tau)
            lab["grow"] = st["grow"].to_numpy()
            lab["warning_active"] = st["warning_active"].to_numpy()
            lab = lab[lab["keep"] | (lab["role"] == "censored")]   # aborted before any event: onsets count
            lab["score"] = find(mons, kind, layer, "all").score(ts.rows(layer, lab["grow"].to_numpy()))
            rows.append({"response": resp, "monitor": kind, "layer": int(layer), "shift": shift,
                         "threshold": float((ts.manifests[0].get("online_warnings") or {}).get("threshold", np.nan)),
                         "shards": sorted(map(str, ps)),
                         **online_summary(lab, "score", K, window_factor)})
    return pd.DataFrame(rows)
