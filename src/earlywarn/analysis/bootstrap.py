"""Episode bootstrap: resample whole episodes (with replacement) for intervals on AUROC/AUPRC.

Steps of one rollout are correlated, so the unit of resampling is the episode: a draw picks
``n_episodes`` episodes with replacement (multinomial counts) and every step of an episode
enters with weight = its count. The metrics of a draw are the *weighted* AUROC and average
precision, identical to scikit-learn's with ``sample_weight`` (and to the metrics of the data
with repeated episodes), computed for many draws at once by :func:`weighted_auroc_ap`.
The interval is the percentile interval of the draws where the metric is defined. The
episode-level variant (``variant = "episode"``, one row per episode scored by its maximum
step score, :func:`earlywarn.analysis.evaluate.episode_rows`) is resampled the same way (each
episode is then one row).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from earlywarn.analysis.evaluate import EPISODE, VARIANTS, binary_metrics, episode_rows, monitor_columns
from earlywarn.analysis.labels import eval_rows


def weighted_auroc_ap(y: np.ndarray, s: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted AUROC and AP of scores ``s`` (n,) with labels ``y`` (n,) for each weight row of
    ``W`` (B, n) → two arrays (B,), NaN where a draw has no positive or no negative weight.
    Ties are handled as scikit-learn does (one threshold per distinct score)."""
    y = np.asarray(y).astype(np.float64)
    s = np.asarray(s, dtype=np.float64)
    W = np.atleast_2d(np.asarray(W, dtype=np.float64))
    order = np.argsort(-s, kind="mergesort")
    y, s, W = y[order], s[order], W[:, order]
    last = np.r_[s[1:] != s[:-1], True]               # last index of each tie group
    tp = np.cumsum(W * y, axis=1)[:, last]            # (B, G) weight of positives with score >= g
    fp = np.cumsum(W * (1.0 - y), axis=1)[:, last]
    P, N = tp[:, -1], fp[:, -1]
    tp0 = np.hstack([np.zeros((len(W), 1)), tp])
    fp0 = np.hstack([np.zeros((len(W), 1)), fp])
    with np.errstate(invalid="ignore", divide="ignore"):
        area = np.sum(np.diff(fp0, axis=1) * (tp0[:, 1:] + tp0[:, :-1]) / 2.0, axis=1)
        auroc = area / (P * N)
        prec = np.where(tp + fp > 0, tp / np.where(tp + fp > 0, tp + fp, 1.0), 0.0)
        ap = np.sum(np.diff(tp0, axis=1) * prec, axis=1) / P
    bad = (P <= 0) | (N <= 0)
    auroc[bad] = np.nan
    ap[bad] = np.nan
    return auroc, ap


def episode_counts(n_episodes: int, draws: int, rng: np.random.Generator) -> np.ndarray:
    """(draws, n_episodes) counts of a resample-with-replacement of the episodes."""
    return rng.multinomial(n_episodes, np.full(n_episodes, 1.0 / n_episodes), size=draws)


def bootstrap_ci(y: np.ndarray, scores: dict[str, np.ndarray], episodes: np.ndarray, draws: int = 2000,
                 level: float = 0.95, seed: int = 0, chunk: int = 250) -> dict[str, dict]:
    """Percentile intervals for every score vector in ``scores`` (each (n,)) on the same rows.

    Parameters
    ----------
    y : (n,) labels; episodes : (n,) episode id of each row (the resampling unit).
    Returns {name: {"auroc": (lo, hi), "auprc": (lo, hi), "valid": draws with both classes}}.
    """
    codes = np.unique(np.asarray(episodes), return_inverse=True)[1]
    n_eps = int(codes.max()) + 1 if len(codes) else 0
    rng = np.random.default_rng(seed)
    a = (1.0 - level) / 2.0
    res = {k: {"auroc": [], "auprc": []} for k in scores}
    if n_eps == 0:
        return {k: {"auroc": (np.nan, np.nan), "auprc": (np.nan, np.nan), "valid": 0} for k in scores}
    done = 0
    while done < draws:
        b = min(chunk, draws - done)
        C = episode_counts(n_eps, b, rng)
        W = C[:, codes]
        for k, s in scores.items():
            if not np.all(np.isfinite(s)):
                res[k]["auroc"].append(np.full(b, np.nan))
                res[k]["auprc"].append(np.full(b, np.nan))
                continue
            au, ap = weighted_auroc_ap(y, s, W)
            res[k]["auroc"].append(au)
            res[k]["auprc"].append(ap)
        done += b
    out = {}
    for k, r in res.items():
        au, ap = np.concatenate(r["auroc"]), np.concatenate(r["auprc"])
        ok = np.isfinite(au)
        out[k] = {"valid": int(ok.sum())}
        for name, v in (("auroc", au), ("auprc", ap)):
            v = v[np.isfinite(v)]
            out[k][name] = (float(np.quantile(v, a)), float(np.quantile(v, 1 - a))) if len(v) else (np.nan, np.nan)
    return out


def bootstrap_table(scores: pd.DataFrame, draws: int = 2000, level: float = 0.95, seed: int = 0,
                    protocol: str = "") -> pd.DataFrame:
    """Intervals and task/seed summaries for every monitor column on the evaluate partition.

    Rows: ``group = "episodes"`` (point estimate + bootstrap interval), ``group = "task"`` and
    ``group = "seed"`` (point estimate within each task / seed, ``group_value``), for the step
    variants and the episode-level one. Folds are pooled. The same episode draws (seeded)
    serve every monitor of one (shift, variant).
    """
    ev = scores[scores["partition"] == "evaluate"]
    cols = monitor_columns(scores)
    rows = []
    for si, shift in enumerate(sorted(set(ev["shift"]))):
        sub = ev[ev["shift"] == shift]
        for vi, variant in enumerate(VARIANTS + (EPISODE,)):
            if variant == EPISODE:
                r = episode_rows(eval_rows(sub, with_successes=True), [c for _, _, c in cols])
            else:
                r = eval_rows(sub, with_successes=(variant == "with_successes"))
            y = r["y"].to_numpy()
            svec = {col: r[col].to_numpy(float) for _, _, col in cols}
            ci = bootstrap_ci(y, svec, r["episode_id"].to_numpy(), draws, level,
                              seed=[seed, si, vi]) if len(r) else {}
            for kind, layer, col in cols:
                base = {"protocol": protocol, "monitor": kind, "layer": layer, "shift": shift,
                        "variant": variant, "level": level, "draws": draws}
                m = binary_metrics(y, svec[col]) if len(r) else {"auroc": np.nan, "auprc": np.nan,
                                                                 "prevalence": np.nan, "n_pos": 0, "n_neg": 0}
                c = ci.get(col, {"auroc": (np.nan, np.nan), "auprc": (np.nan, np.nan), "valid": 0})
                rows.append({**base, "group": "episodes", "group_value": "all",
                             "n_episodes": r["episode_id"].nunique(), **m,
                             "auroc_lo": c["auroc"][0], "auroc_hi": c["auroc"][1],
                             "auprc_lo": c["auprc"][0], "auprc_hi": c["auprc"][1], "valid": c["valid"]})
                for gname, gcol in (("task", "task_id"), ("seed", "seed")):
                    for gv, g in r.groupby(gcol):
                        mg = binary_metrics(g["y"].to_numpy(), g[col].to_numpy(float))
                        rows.append({**base, "group": gname, "group_value": str(gv),
                                     "n_episodes": g["episode_id"].nunique(), **mg})
    return pd.DataFrame(rows)
