"""The fit stage's library call: every registered monitor at every layer, per fold.

For each fold of a split the fitting episodes' kept label rows are taken once; each monitor
then learns from the rows its :attr:`~earlywarn.analysis.monitors.Monitor.fit_rows` names
(every kept step with y = episode failed, the capped label subset with y = the label, every
step of the fitting episodes, post-failure ones included, with y = episode failed, or every kept
step with y = its label), read lazily
from the traces (:meth:`~earlywarn.traces.traceset.TraceSet.rows`).

Which layers: a monitor with ``sweep`` set (the activation probes) at every layer; a layer
monitor without it (the learned baselines, e.g. :mod:`earlywarn.analysis.monitors.safemlp`) only at the
layers ``baselines.layers`` names (:func:`~earlywarn.analysis.monitors.baseline_layers`); an
observation monitor (``source`` ``state`` or ``image``) once per fold, on the rows its
:meth:`~earlywarn.analysis.monitors.Monitor.features` returns (layer -1; undefined, with the
reason logged, when the traces do not record that observation).

A mean direction fitted on shifted episodes may mostly measure the shift itself (a constant
within the failed episodes it ranks) rather than failure. So for every mean direction the fit
stage records, in ``meta.diagnostics["cosine_shift_offset"]``, its cosine with the offset
between the fitting collection's fit-shift and clean episode means (episodes averaged first,
as the direction does; NaN when the traces hold no clean episodes of the fold's tasks).
"""
from __future__ import annotations

import logging
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.labels import fit_subset
from earlywarn.analysis.monitors import MONITORS, MeanDirection, Monitor, MonitorMeta, baseline_layers
from earlywarn.analysis.observations import FeaturesUnavailable

log = logging.getLogger(__name__)


def monitor_kinds(cfg: Mapping) -> list[str]:
    """The monitor kinds ``fit.monitors`` selects (``all``: every registered one), in registry
    order."""
    want = cfg.get("fit", {}).get("monitors", "all")
    return list(MONITORS) if want == "all" else [k for k in MONITORS if k in set(want)]


def config_keys() -> list[str]:
    """Config keys that reach the fit stage: the labelled subset's, the layers, and every
    registered monitor's own parameters."""
    own = [k for cls in MONITORS.values() for k in cls.config_keys]
    return list(dict.fromkeys(["labels.horizon_k", "labels.negative_cap", "labels.seed", "capture.layers",
                               "fit.monitors", "fit.shift", "baselines.layers"] + own))


def _grows(traces, rows: pd.DataFrame, index: Mapping[str, int]) -> np.ndarray:
    return traces.offsets[rows["shard"].map(index).to_numpy(int)] + rows["row"].to_numpy(np.int64)


def fit_monitors(traces, labels: pd.DataFrame, split: Mapping, layers: Sequence[int], cfg: Mapping,
                 protocol: str, progress: bool = False) -> list[Monitor]:
    """Fit every monitor of :func:`monitor_kinds` at every layer and fold.

    Parameters
    ----------
    traces : :class:`~earlywarn.traces.traceset.TraceSet` of the fitting collection's shards.
    labels : label table of the fitting collection (``shard`` = shard path; its clean episodes
        serve the shift-offset diagnostic when ``traces`` holds their shards).
    split : the protocol's split (:func:`earlywarn.analysis.splits.load_split`).
    layers : decoder layers to fit.
    cfg : config subset with ``labels.horizon_k``, ``labels.negative_cap``, ``labels.seed`` and
        every monitor's :attr:`~earlywarn.analysis.monitors.Monitor.config_keys`.

    Returns
    -------
    list of fitted monitors, ordered by fold, layer, then registry order; each fold's
    observation monitors (layer -1) come after its layers.
    """
    index = {str(p): i for i, p in enumerate(traces.paths)}
    K = int(cfg["labels"]["horizon_k"])
    kinds = monitor_kinds(cfg)
    fit_shift = cfg.get("fit", {}).get("shift")
    held = labels[labels["keep"] & labels["shard"].isin(set(index))]
    out: list[Monitor] = []
    for fold in split["folds"]:
        fe = labels[labels["episode_id"].isin(set(fold["fit"])) & labels["keep"]]
        offset_rows = held[(held["shift"] == "clean") & held["task_id"].isin(set(fe["task_id"]))]
        offset_rows = pd.concat([fe[fe["shift"] == fit_shift], offset_rows]).drop_duplicates(["episode_id", "t"])
        sub = fit_subset(fe, None, cfg["labels"]["negative_cap"], cfg["labels"]["seed"])
        fa = labels[labels["episode_id"].isin(set(fold["fit"])) & labels["shard"].isin(set(index))]
        rows = {"episodes": (fe, (~fe["success"].to_numpy(bool)).astype(np.int8), fe["episode_id"].to_numpy()),
                "labelled": (sub, sub["y"].to_numpy(), sub["episode_id"].to_numpy()),
                "steps": (fe, fe["y"].to_numpy(), fe["episode_id"].to_numpy()),
                "trajectories": (fa, (~fa["success"].to_numpy(bool)).astype(np.int8), fa["episode_id"].to_numpy())}
        grows = {k: _grows(traces, r, index) for k, (r, _, _) in rows.items()}
        log.info("fold %s: %d episodes, %d kept rows, labelled subset %d pos / %d neg rows",
                 fold["name"], fe["episode_id"].nunique(), len(fe), int(sub["y"].sum()),
                 int(len(sub) - sub["y"].sum()))
        eps = sorted(fe["episode_id"].unique())
        it = layers
        if progress:
            from tqdm import tqdm
            it = tqdm(layers, desc=f"fit {protocol}/{fold['name']}", unit="layer")
        at = set(baseline_layers(cfg, layers))
        for layer in it:
            for kind in kinds:
                cls = MONITORS[kind]
                if cls.source != "layer" or not (cls.sweep or int(layer) in at):
                    continue
                meta = MonitorMeta(policy=traces.policy, site=traces.site, layer=int(layer), d=traces.d, K=K,
                                   protocol=protocol, fold=fold["name"], fit_episodes=eps)
                _, y, groups = rows[cls.fit_rows]
                m = cls.from_config(meta, cfg).fit(traces.rows(layer, grows[cls.fit_rows]), y, groups)
                if not m.defined_:
                    log.warning("layer %d fold %s: %s undefined: %s", layer, fold["name"], m.kind, m.reason_)
                if isinstance(m, MeanDirection):
                    c = shift_offset_cosine(m, traces, offset_rows, _grows(traces, offset_rows, index), fit_shift)
                    m.meta.diagnostics["cosine_shift_offset"] = c
                    log.info("layer %d fold %s: direction . (%s - clean offset) cosine %.3f", layer,
                             fold["name"], fit_shift, c)
                out.append(m)
        for kind in kinds:
            cls = MONITORS[kind]
            if cls.source == "layer":
                continue
            if not cls.available(traces):
                log.info("fold %s: %s left out: the traces do not record its %s features", fold["name"], kind,
                         cls.source)
                continue
            meta = MonitorMeta(policy=traces.policy, site=cls.source, layer=-1, K=K, protocol=protocol,
                               fold=fold["name"], fit_episodes=eps)
            m = cls.from_config(meta, cfg)
            _, y, groups = rows[cls.fit_rows]
            try:
                X = m.features(traces, grows[cls.fit_rows])
            except FeaturesUnavailable as err:
                m.fit(np.zeros((0, 0)), np.zeros(0, np.int8), np.zeros(0))   # no rows: undefined, with its arrays
                m.defined_, m.reason_ = False, f"no {cls.source} features: {err}"
            else:
                m.fit(X, y, groups)
            if not m.defined_:
                log.warning("fold %s: %s undefined: %s", fold["name"], m.kind, m.reason_)
            else:
                log.info("fold %s: %s fitted on %d rows of %d %s features", fold["name"], m.kind, len(y),
                         X.shape[1], cls.source)
            out.append(m)
    return out


def shift_offset_cosine(direction: MeanDirection, traces, rows: pd.DataFrame, grows: np.ndarray,
                        fit_shift: str) -> float:
    """Cosine of a fitted mean direction with the unit offset (mean of the ``fit_shift``
    episodes − mean of the clean episodes) over ``rows`` (kept label rows of both), each episode
    averaged first; NaN when either side has no episode or the direction is undefined."""
    shifted = (rows["shift"] == fit_shift).to_numpy()
    if not direction.defined_ or shifted.all() or not shifted.any():
        return float("nan")
    meta = MonitorMeta(policy=direction.meta.policy, site=direction.meta.site, layer=direction.meta.layer,
                       d=direction.meta.d)
    off = MeanDirection(meta).fit(traces.rows(direction.meta.layer, grows), shifted.astype(np.int8),
                                  rows["episode_id"].to_numpy())
    return float(direction.direction_ @ off.direction_) if off.defined_ else float("nan")
