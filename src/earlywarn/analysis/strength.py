"""The strength sweep: does a monitor track failure, or the shift itself?

Collections that record one shift at several strengths (``collections.<name>.strength``, listed
in ``strength_sweep.collections``) are scored by a protocol's fitted monitors (fold ``all``)
without refitting. Per strength: the success rate, and for every monitor its score on the
*successful* episodes (each episode's mean step score, averaged over the successful episodes),
standardised by the clean successful episodes of the protocol's calibration collection
(z = (mean − the clean mean) / the clean episodes' standard deviation). A monitor that warns of
failure should not drift with the strength on episodes that succeed; one that measures the
shift does (action disagreement under input noise is the known case: arXiv 2605.30660). A score
the calibration collection did not record (action disagreement is computed only on the shards its
tables read) has no z (``referenced`` False); its raw mean on the successful episodes is reported
instead. Intervals: percentile bootstrap over episodes (``bootstrap.draws``, seeded).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.evaluate import TRACE_SCORES, score_col, score_rows
from earlywarn.analysis.observations import FeaturesUnavailable


def episode_means(traces, monitors: Sequence, layer: int) -> pd.DataFrame:
    """One row per episode of ``traces``: its collection-independent ids, success, strength and
    the mean step score of every monitor of ``monitors`` (fold ``all``; layer monitors at
    ``layer``) and of the trace's own scores."""
    st = traces.steps
    grows = st["grow"].to_numpy(np.int64)
    cols = {}
    layer_mons = [m for m in monitors if m.source == "layer" and int(m.meta.layer) == int(layer) and m.meta.fold == "all"]
    if layer_mons:
        sc = score_rows(traces, layer, grows, layer_mons)
        for i, m in enumerate(layer_mons):
            cols[score_col(m.kind, layer)] = sc[i]
    for m in (m for m in monitors if m.source != "layer" and m.meta.fold == "all"):
        try:
            cols[score_col(m.kind, -1)] = m.score(m.features(traces, grows)) if m.defined_ else np.full(len(grows), np.nan)
        except FeaturesUnavailable:
            cols[score_col(m.kind, -1)] = np.full(len(grows), np.nan)
    for name in TRACE_SCORES:
        if name in st.columns:
            cols[name] = st[name].to_numpy(float)
    df = pd.DataFrame({"episode_id": st["episode_id"].to_numpy(), **cols})
    means = df.groupby("episode_id", sort=True).mean()
    eps = traces.episodes.set_index("episode_id")[["shift", "strength", "task_id", "seed", "success"]]
    return eps.join(means, how="inner").reset_index()


def _boot_mean(v: np.ndarray, draws: int, rng, level: float) -> tuple[float, float]:
    v = v[np.isfinite(v)]
    if len(v) < 2:
        return np.nan, np.nan
    m = rng.choice(v, size=(draws, len(v)), replace=True).mean(axis=1)
    a = (1 - level) / 2
    return float(np.quantile(m, a)), float(np.quantile(m, 1 - a))


def strength_table(sweep: pd.DataFrame, reference: pd.DataFrame, draws: int = 2000, level: float = 0.95,
                   seed: int = 0) -> pd.DataFrame:
    """Per (strength, score column) of the sweep's episode means: episodes, successes, the
    success rate with its bootstrap interval, the successful episodes' mean score and its
    interval, and the same standardised by ``reference`` (clean successful calibration
    episodes: z = (mean − their mean) / their standard deviation; NaN, with ``referenced``
    False, for a column that the reference did not record, whose raw mean is then the number)."""
    rng = np.random.default_rng(seed)
    id_cols = {"episode_id", "shift", "strength", "task_id", "seed", "success"}
    cols = [c for c in sweep.columns if c not in id_cols]
    ref = reference[reference["success"].astype(bool)]
    # each score's finite values on the clean successes; a score the reference did not record
    # (action disagreement is computed only on the shards its tables read, not on clean
    # calibration) has none, so no z: its raw mean stands alone
    clean = {c: ref[c].to_numpy(float) if c in ref.columns else np.empty(0) for c in cols}
    clean = {c: r[np.isfinite(r)] for c, r in clean.items()}
    rows = []
    for strength, g in sweep.groupby("strength", sort=True):
        succ = g["success"].astype(bool).to_numpy()
        lo, hi = _boot_mean(succ.astype(float), draws, rng, level)
        for c in cols:
            v = g.loc[succ, c].to_numpy(float)
            mlo, mhi = _boot_mean(v, draws, rng, level)
            r = clean[c]
            mu, sd = float(r.mean()) if len(r) else np.nan, float(r.std(ddof=1)) if len(r) > 1 else np.nan
            mean = float(np.nanmean(v)) if np.isfinite(v).any() else np.nan
            z = (lambda x: (x - mu) / sd if np.isfinite(sd) and sd > 0 else np.nan)
            rows.append({"strength": float(strength), "column": c, "n_episodes": int(len(g)), "n_success": int(succ.sum()),
                         "success_rate": float(succ.mean()), "success_lo": lo, "success_hi": hi,
                         "score_success": mean, "score_lo": mlo, "score_hi": mhi,
                         "z": z(mean), "z_lo": z(mlo), "z_hi": z(mhi), "n_reference": int(len(ref)),
                         "referenced": bool(len(r)),
                         "shift": str(g["shift"].iloc[0])})
    return pd.DataFrame(rows)
