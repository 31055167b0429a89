"""The fit stage's library call: every registered monitor at every layer, per fold.

For each fold of a split the fitting episodes' kept label rows are taken once; each monitor
then learns from the rows its :attr:`~earlywarn.analysis.monitors.Monitor.fit_rows` names
(every kept step with y = episode failed, or the capped label subset with y = the label), read
lazily from the traces (:meth:`~earlywarn.traces.traceset.TraceSet.rows`).
"""
from __future__ import annotations

import logging
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.labels import fit_subset
from earlywarn.analysis.monitors import MONITORS, Monitor, MonitorMeta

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
                               "fit.monitors"] + own))


def _grows(traces, rows: pd.DataFrame, index: Mapping[str, int]) -> np.ndarray:
    return traces.offsets[rows["shard"].map(index).to_numpy(int)] + rows["row"].to_numpy(np.int64)


def fit_monitors(traces, labels: pd.DataFrame, split: Mapping, layers: Sequence[int], cfg: Mapping,
                 protocol: str, progress: bool = False) -> list[Monitor]:
    """Fit every monitor of :func:`monitor_kinds` at every layer and fold.

    Parameters
    ----------
    traces : :class:`~earlywarn.traces.traceset.TraceSet` of the fitting collection's shards.
    labels : label table of the fitting collection (``shard`` = shard path).
    split : the protocol's split (:func:`earlywarn.analysis.splits.load_split`).
    layers : decoder layers to fit.
    cfg : config subset with ``labels.horizon_k``, ``labels.negative_cap``, ``labels.seed`` and
        every monitor's :attr:`~earlywarn.analysis.monitors.Monitor.config_keys`.

    Returns
    -------
    list of fitted monitors, ordered by fold, layer, then registry order.
    """
    index = {str(p): i for i, p in enumerate(traces.paths)}
    K = int(cfg["labels"]["horizon_k"])
    kinds = monitor_kinds(cfg)
    out: list[Monitor] = []
    for fold in split["folds"]:
        fe = labels[labels["episode_id"].isin(set(fold["fit"])) & labels["keep"]]
        sub = fit_subset(fe, None, cfg["labels"]["negative_cap"], cfg["labels"]["seed"])
        rows = {"episodes": (fe, (~fe["success"].to_numpy(bool)).astype(np.int8), fe["episode_id"].to_numpy()),
                "labelled": (sub, sub["y"].to_numpy(), sub["episode_id"].to_numpy())}
        grows = {k: _grows(traces, r, index) for k, (r, _, _) in rows.items()}
        log.info("fold %s: %d episodes, %d kept rows, labelled subset %d pos / %d neg rows",
                 fold["name"], fe["episode_id"].nunique(), len(fe), int(sub["y"].sum()),
                 int(len(sub) - sub["y"].sum()))
        eps = sorted(fe["episode_id"].unique())
        it = layers
        if progress:
            from tqdm import tqdm
            it = tqdm(layers, desc=f"fit {protocol}/{fold['name']}", unit="layer")
        for layer in it:
            for kind in kinds:
                cls = MONITORS[kind]
                meta = MonitorMeta(policy=traces.policy, site=traces.site, layer=int(layer), d=traces.d, K=K,
                                   protocol=protocol, fold=fold["name"], fit_episodes=eps)
                _, y, groups = rows[cls.fit_rows]
                m = cls.from_config(meta, cfg).fit(traces.rows(layer, grows[cls.fit_rows]), y, groups)
                if not m.defined_:
                    log.warning("layer %d fold %s: %s undefined: %s", layer, fold["name"], m.kind, m.reason_)
                out.append(m)
    return out
