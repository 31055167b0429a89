"""Bootstrap intervals that know the design, and paired differences on the same draws.

Steps of one rollout are correlated, and episodes of one task share a scene and an instruction,
so a draw resamples the tasks (with replacement) and then, inside each drawn task, its episodes
(with replacement) (``bootstrap.resample: tasks``, the default; ``episodes``: the episodes
alone), and every step of an episode enters with weight = its count. The metrics of a draw are the *weighted* AUROC and average
precision, identical to scikit-learn's with ``sample_weight`` (and to the metrics of the data
with repeated episodes), computed for many draws at once by :func:`weighted_auroc_ap`.
The interval is the percentile interval of the draws where the metric is defined. The
episode-level variants (``episode`` and the time-matched ones, one row per episode,
:func:`earlywarn.analysis.evaluate.variant_rows`) are resampled the same way (each episode is
then one row). Every monitor and variant of one shift uses the same draws, so the difference
of two monitors is bootstrapped as a pair (:func:`bootstrap_table`'s ``paired``).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from earlywarn.analysis.evaluate import binary_metrics, monitor_columns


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


#: what a bootstrap draw resamples (``bootstrap.resample``): the tasks then their episodes ("tasks
#: like these"), each task's episodes with the tasks fixed ("these tasks"), or the episodes alone
RESAMPLE = ("tasks", "stratified", "episodes")
#: what each resampling's interval bounds, in words (captions)
RESAMPLE_WORDS = {"tasks": "tasks, then episodes within them, resampled: tasks like these",
                  "stratified": "episodes resampled within each task, the tasks fixed: these tasks",
                  "episodes": "episodes resampled"}


def design_counts(groups: np.ndarray, draws: int, rng: np.random.Generator, resample: str = "tasks") -> np.ndarray:
    """(draws, n_episodes) counts of a bootstrap that knows the design: ``resample = "tasks"``
    draws the tasks (``groups`` (E,): each episode's task) with replacement, then, inside each
    drawn task, as many of its episodes with replacement; ``"stratified"`` keeps every task
    and draws its episodes with replacement; ``"episodes"`` draws the episodes alone (the
    study's flat episode bootstrap)."""
    groups = np.asarray(groups)
    E = len(groups)
    if resample == "episodes" or E == 0:
        return episode_counts(E, draws, rng) if E else np.zeros((draws, 0), np.int64)
    if resample not in RESAMPLE:
        raise ValueError(f"bootstrap.resample = {resample!r} is not allowed (allowed values: {', '.join(RESAMPLE)})")
    tasks, codes = np.unique(groups, return_inverse=True)
    members = [np.flatnonzero(codes == k) for k in range(len(tasks))]
    out = np.zeros((draws, E), np.int64)
    if resample == "stratified":          # the tasks fixed: each one's episodes resampled within it
        for m in members:
            out[:, m] = rng.multinomial(len(m), np.full(len(m), 1.0 / len(m)), size=draws)
        return out
    picks = rng.integers(0, len(tasks), size=(draws, len(tasks)))
    for b in range(draws):
        for k in picks[b]:
            m = members[k]
            out[b, m] += rng.multinomial(len(m), np.full(len(m), 1.0 / len(m)))
    return out


def draw_metrics(y: np.ndarray, scores: dict[str, np.ndarray], rows_ep: np.ndarray, counts: np.ndarray,
                 chunk: int = 250) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Weighted AUROC and AP (draws,) of every score vector on the same rows: row i of a draw
    weighs ``counts[draw, rows_ep[i]]`` (its episode's count); NaN where a draw lacks a class or
    a score is not finite."""
    B = counts.shape[0]
    out = {k: (np.full(B, np.nan), np.full(B, np.nan)) for k in scores}
    for start in range(0, B, chunk):
        W = counts[start:start + chunk][:, rows_ep]
        for k, s in scores.items():
            if not len(s) or not np.all(np.isfinite(s)):
                continue
            au, ap = weighted_auroc_ap(y, s, W)
            out[k][0][start:start + chunk] = au
            out[k][1][start:start + chunk] = ap
    return out


def percentile_interval(v: np.ndarray, level: float) -> tuple[float, float]:
    v = v[np.isfinite(v)]
    a = (1.0 - level) / 2.0
    return (float(np.quantile(v, a)), float(np.quantile(v, 1 - a))) if len(v) else (np.nan, np.nan)


def bootstrap_ci(y: np.ndarray, scores: dict[str, np.ndarray], episodes: np.ndarray, draws: int = 2000,
                 level: float = 0.95, seed: int = 0, chunk: int = 250, tasks: np.ndarray | None = None,
                 resample: str = "episodes") -> dict[str, dict]:
    """Percentile intervals for every score vector in ``scores`` (each (n,)) on the same rows.

    Parameters
    ----------
    y : (n,) labels; episodes : (n,) episode id of each row (the resampling unit); tasks : (n,)
    each row's task (needed with ``resample = "tasks"``, :func:`design_counts`).
    Returns {name: {"auroc": (lo, hi), "auprc": (lo, hi), "valid": draws with both classes}}.
    """
    uniq, codes = np.unique(np.asarray(episodes), return_inverse=True)
    if len(uniq) == 0:
        return {k: {"auroc": (np.nan, np.nan), "auprc": (np.nan, np.nan), "valid": 0} for k in scores}
    ep_task = None
    if tasks is not None:
        ep_task = np.empty(len(uniq), dtype=np.asarray(tasks).dtype)
        ep_task[codes] = np.asarray(tasks)
    counts = design_counts(ep_task if ep_task is not None else np.zeros(len(uniq)), draws,
                           np.random.default_rng(seed), resample if ep_task is not None else "episodes")
    res = draw_metrics(y, scores, codes, counts, chunk)
    return {k: {"valid": int(np.isfinite(au).sum()), "auroc": percentile_interval(au, level),
                "auprc": percentile_interval(ap, level)} for k, (au, ap) in res.items()}


def paired_columns(cols) -> tuple[list, list]:
    """(headline, baselines) among score columns ``cols`` [(monitor, layer, column)]: the
    headline monitors are those of the policy's internals (role ``activations`` or ``learned``)
    at the deepest layer they hold; the baselines every observation and clock monitor and the
    trace's own scores (action disagreement)."""
    from earlywarn.analysis.evaluate import TRACE_SCORES
    from earlywarn.analysis.monitors import MONITORS

    inner = [c for c in cols if c[0] in MONITORS and MONITORS[c[0]].role in ("activations", "learned")]
    deepest = max((c[1] for c in inner), default=None)
    head = [c for c in inner if c[1] == deepest]
    base = [c for c in cols if (c[0] in MONITORS and MONITORS[c[0]].role in ("observation", "clock"))
            or c[0] in TRACE_SCORES]
    return head, base


def detectable(se: float, level: float = 0.95, power: float = 0.8) -> float:
    """The minimum detectable difference of a paired difference with bootstrap standard error
    ``se``: the true difference that a two-sided test at ``1 − level`` finds with probability
    ``power`` under a normal approximation, (z_{(1+level)/2} + z_power) · se."""
    from statistics import NormalDist

    z = NormalDist()
    return float((z.inv_cdf(0.5 + float(level) / 2) + z.inv_cdf(float(power))) * se) if np.isfinite(se) else np.nan


def _pair_row(a: np.ndarray, b: np.ndarray, point_a: float, point_b: float, level: float) -> dict:
    """Δ = a − b on the data and over the draws: interval, one-sided p, its standard error and
    minimum detectable difference at 80 % power (:func:`detectable`)."""
    d = a - b
    ok = np.isfinite(d)
    lo, hi = percentile_interval(d, level)
    se = float(np.std(d[ok], ddof=1)) if ok.sum() > 1 else np.nan
    return {"auroc": point_a, "baseline_auroc": point_b, "delta": point_a - point_b, "delta_lo": lo, "delta_hi": hi,
            "p_one_sided": float((d[ok] <= 0).mean()) if ok.any() else np.nan, "valid": int(ok.sum()),
            "se": se, "mdd80": detectable(se, level)}


#: the references every monitor is set beside in a replicate table's paired differences: the task's
#: failure rate (knows the task, not the time) and the step index (knows the time, not the task)
REFERENCES = ("taskrate", "stepindex")


def replicate_table(scores: pd.DataFrame, draws: int = 2000, level: float = 0.95, seed: int = 0, protocol: str = "",
                    resample: str = "stratified") -> tuple[pd.DataFrame, pd.DataFrame]:
    """:func:`bootstrap_table` for a split whose folds are replicates (``aggregate = "mean"``:
    the seen / unseen protocols' seeds, :mod:`earlywarn.analysis.splits`): every number is the
    mean over the folds of the fold's metric on its own evaluate episodes. A draw resamples the
    evaluated episodes of all folds once (:func:`design_counts`, by default ``stratified``: the
    tasks fixed) and every fold reads its episodes' counts from it, so the folds, the monitors
    and the variants share the draws; the mean of a draw is undefined where a fold's is.

    Returns ``(table, paired)``: ``table`` has ``group = "episodes"`` rows (the mean, its interval,
    ``n_episodes`` the distinct evaluated episodes) and ``group = "fold"`` rows (each fold's point
    estimate); ``paired`` gives every monitor column against each of :data:`REFERENCES` present
    (Δ of the means, interval, one-sided p, standard error and minimum detectable difference)."""
    from earlywarn.analysis.evaluate import ALL_VARIANTS, variant_rows

    ev = scores[scores["partition"] == "evaluate"]
    cols = monitor_columns(scores)
    names = [c for _, _, c in cols]
    refs = [c for c in cols if c[0] in REFERENCES]
    folds = list(dict.fromkeys(ev["fold"]))
    rows, pairs = [], []
    nan = np.full(draws, np.nan)
    for si, shift in enumerate(sorted(set(ev["shift"]))):
        sub = ev[ev["shift"] == shift]
        eps = sub.drop_duplicates("episode_id")[["episode_id", "task_id"]]
        counts = design_counts(eps["task_id"].to_numpy(), draws, np.random.default_rng([seed, si]), resample)
        pos = {e: i for i, e in enumerate(eps["episode_id"])}
        for variant in ALL_VARIANTS:
            point = {c: [] for c in names}
            drawn = {c: [] for c in names}
            n_eps = []
            for fold in folds:
                r = variant_rows(sub[sub["fold"] == fold], variant, names)
                y = r["y"].to_numpy()
                svec = {c: r[c].to_numpy(float) for c in names}
                res = draw_metrics(y, svec, r["episode_id"].map(pos).to_numpy(np.int64), counts) if len(r) else {}
                n_eps.append(r["episode_id"].nunique())
                for kind, layer, c in cols:
                    m = binary_metrics(y, svec[c]) if len(r) else {"auroc": np.nan, "auprc": np.nan,
                                                                   "prevalence": np.nan, "n_pos": 0, "n_neg": 0}
                    point[c].append(m)
                    drawn[c].append(res.get(c, (nan, nan)))
                    rows.append({"protocol": protocol, "monitor": kind, "layer": layer, "shift": shift,
                                 "variant": variant, "level": level, "draws": draws, "resample": resample,
                                 "group": "fold", "group_value": str(fold), "n_episodes": n_eps[-1], **m})
            mean = {}
            for kind, layer, c in cols:
                au = np.mean([d[0] for d in drawn[c]], axis=0)
                ap = np.mean([d[1] for d in drawn[c]], axis=0)
                pm = {k: float(np.mean([m[k] for m in point[c]])) for k in ("auroc", "auprc", "prevalence")}
                pm.update({k: int(sum(m[k] for m in point[c])) for k in ("n_pos", "n_neg")})
                mean[c] = (au, pm["auroc"])
                lo, hi = percentile_interval(au, level)
                plo, phi = percentile_interval(ap, level)
                rows.append({"protocol": protocol, "monitor": kind, "layer": layer, "shift": shift, "variant": variant,
                             "level": level, "draws": draws, "resample": resample, "group": "episodes",
                             "group_value": "mean", "n_episodes": len(eps), "n_folds": len(folds), **pm,
                             "auroc_lo": lo, "auroc_hi": hi, "auprc_lo": plo, "auprc_hi": phi,
                             "valid": int(np.isfinite(au).sum())})
            for kind, layer, c in cols:
                for bk, bl, bc in refs:
                    if bc == c:
                        continue
                    pairs.append({"protocol": protocol, "shift": shift, "variant": variant, "monitor": kind,
                                  "layer": layer, "baseline": bk, "baseline_layer": bl,
                                  **_pair_row(mean[c][0], mean[bc][0], mean[c][1], mean[bc][1], level),
                                  "n_episodes": len(eps), "level": level, "draws": draws, "resample": resample})
    return pd.DataFrame(rows), pd.DataFrame(pairs)


def bootstrap_table(scores: pd.DataFrame, draws: int = 2000, level: float = 0.95, seed: int = 0,
                    protocol: str = "", resample: str = "tasks", aggregate: str = "pool") -> tuple[pd.DataFrame, pd.DataFrame]:
    """Intervals and task/seed summaries for every monitor column on the evaluate partition,
    and the paired differences of the headline monitors against every baseline.

    Returns ``(table, paired)``. ``table``: ``group = "episodes"`` rows (point estimate +
    bootstrap interval), ``group = "task"`` and ``group = "seed"`` rows (point estimate within
    each task / seed, ``group_value``), for every variant of
    :data:`earlywarn.analysis.evaluate.ALL_VARIANTS`. Folds are pooled. Within one shift every
    variant and every monitor is computed on the *same* draws (:func:`design_counts` over its
    evaluate episodes: tasks, then episodes within them, by default), so ``paired`` can give,
    per (shift, variant, headline monitor, baseline), Δ = metric(monitor) − metric(baseline)
    on the data, the percentile interval of Δ over the draws where both are defined, and the
    one-sided p-value P(Δ ≤ 0) over those draws (H1: the monitor beats the baseline), its standard
    error over the draws and the minimum detectable difference at 80 % power (:func:`detectable`).
    ``aggregate = "mean"`` (folds that are replicates): :func:`replicate_table`."""
    from earlywarn.analysis.evaluate import ALL_VARIANTS, variant_rows

    if aggregate == "mean":
        return replicate_table(scores, draws, level, seed, protocol, resample)
    ev = scores[scores["partition"] == "evaluate"]
    cols = monitor_columns(scores)
    names = [c for _, _, c in cols]
    head, base = paired_columns(cols)
    rows, pairs = [], []
    for si, shift in enumerate(sorted(set(ev["shift"]))):
        sub = ev[ev["shift"] == shift]
        eps = sub.drop_duplicates("episode_id")[["episode_id", "task_id"]]
        ep_ids = eps["episode_id"].to_numpy()
        counts = design_counts(eps["task_id"].to_numpy(), draws, np.random.default_rng([seed, si]), resample)
        pos = {e: i for i, e in enumerate(ep_ids)}
        for variant in ALL_VARIANTS:
            r = variant_rows(sub, variant, names)
            y = r["y"].to_numpy()
            svec = {col: r[col].to_numpy(float) for col in names}
            res = draw_metrics(y, svec, r["episode_id"].map(pos).to_numpy(np.int64), counts) if len(r) else {}
            point = {}
            for kind, layer, col in cols:
                base_row = {"protocol": protocol, "monitor": kind, "layer": layer, "shift": shift,
                            "variant": variant, "level": level, "draws": draws, "resample": resample}
                m = binary_metrics(y, svec[col]) if len(r) else {"auroc": np.nan, "auprc": np.nan,
                                                                 "prevalence": np.nan, "n_pos": 0, "n_neg": 0}
                point[col] = m
                au, ap = res.get(col, (np.full(draws, np.nan), np.full(draws, np.nan)))
                lo, hi = percentile_interval(au, level)
                plo, phi = percentile_interval(ap, level)
                rows.append({**base_row, "group": "episodes", "group_value": "all",
                             "n_episodes": r["episode_id"].nunique(), **m, "auroc_lo": lo, "auroc_hi": hi,
                             "auprc_lo": plo, "auprc_hi": phi, "valid": int(np.isfinite(au).sum())})
                for gname, gcol in (("task", "task_id"), ("seed", "seed")):
                    for gv, g in r.groupby(gcol):
                        mg = binary_metrics(g["y"].to_numpy(), g[col].to_numpy(float))
                        rows.append({**base_row, "group": gname, "group_value": str(gv),
                                     "n_episodes": g["episode_id"].nunique(), **mg})
            for hk, hl, hc in head:
                for bk, bl, bc in base:
                    a = res.get(hc, (np.full(draws, np.nan),))[0]
                    b = res.get(bc, (np.full(draws, np.nan),))[0]
                    pairs.append({"protocol": protocol, "shift": shift, "variant": variant, "monitor": hk,
                                  "layer": hl, "baseline": bk, "baseline_layer": bl,
                                  **_pair_row(a, b, point[hc]["auroc"], point[bc]["auroc"], level),
                                  "n_episodes": r["episode_id"].nunique(),
                                  "level": level, "draws": draws, "resample": resample})
    return pd.DataFrame(rows), pd.DataFrame(pairs)


def refit_bootstrap(traces, labels: pd.DataFrame, split, layer: int, cfg, kinds=("logistic", "direction"),
                    draws: int = 200, level: float = 0.95, seed: int = 0, resample: str = "tasks") -> pd.DataFrame:
    """Intervals that also carry the fit set's variability, for the held-out headline rows:
    each draw resamples the *fitting* episodes (tasks, then episodes within them), refits the
    monitor ``kind`` at ``layer`` on them as the fit stage does (a repeated episode counts as
    often as it is drawn), scores the evaluation rows, and resamples those too; the AUROC of the
    labelled steps of the evaluation partition's failed ``fit.shift`` episodes goes into the
    interval. Fold ``all`` only (the heldout protocol).

    Returns one row per kind: ``auroc`` (the monitor fitted on every fitting episode), the
    interval over the refit draws (``refit_lo``, ``refit_hi``), the draws where it was defined,
    and the seconds a draw took.
    """
    import time

    from earlywarn.analysis.labels import fit_subset
    from earlywarn.analysis.monitors import MONITORS, MonitorMeta

    fold = split["folds"][0]
    shift = cfg["fit"]["shift"]
    index = {str(p): i for i, p in enumerate(traces.paths)}
    lab = labels[labels["keep"].astype(bool) & labels["shard"].isin(set(index))]
    fit = lab[lab["episode_id"].isin(set(fold["fit"]))].sort_values(["episode_id", "t"], kind="stable")
    ev = lab[lab["episode_id"].isin(set(fold["evaluate"])) & (lab["shift"] == shift) & ~lab["success"].astype(bool)]

    def grows(r):
        return traces.offsets[r["shard"].map(index).to_numpy(int)] + r["row"].to_numpy(np.int64)
    Xf = traces.gather(layer, grows(fit))
    Xe = traces.gather(layer, grows(ev))
    ye = ev["y"].to_numpy()
    f_eps = fit.drop_duplicates("episode_id")[["episode_id", "task_id"]]
    e_eps = ev.drop_duplicates("episode_id")[["episode_id", "task_id"]]
    f_code = fit["episode_id"].map({e: i for i, e in enumerate(f_eps["episode_id"])}).to_numpy(np.int64)
    e_code = ev["episode_id"].map({e: i for i, e in enumerate(e_eps["episode_id"])}).to_numpy(np.int64)
    rng = np.random.default_rng([seed, 17])
    fcounts = design_counts(f_eps["task_id"].to_numpy(), draws, rng, resample)
    ecounts = design_counts(e_eps["task_id"].to_numpy(), draws, rng, resample)
    rows = []
    for kind in kinds:
        cls = MONITORS[kind]

        def fitted(rows_idx, replicate):
            eids = np.char.add(fit["episode_id"].to_numpy().astype(str)[rows_idx], np.asarray(replicate, str))
            r = fit.iloc[rows_idx].assign(episode_id=eids)
            meta = MonitorMeta(policy=traces.policy, site=traces.site, layer=int(layer), d=traces.d,
                               K=int(cfg["labels"]["horizon_k"]))
            m = cls.from_config(meta, cfg)
            if cls.fit_rows == "labelled":
                r = r.reset_index(drop=True).assign(_pos=np.arange(len(r)))
                sub = fit_subset(r, None, cfg["labels"]["negative_cap"], cfg["labels"]["seed"])
                return m.fit(Xf[rows_idx[sub["_pos"].to_numpy()]], sub["y"].to_numpy(), sub["episode_id"].to_numpy())
            return m.fit(Xf[rows_idx], (~r["success"].to_numpy(bool)).astype(np.int8), r["episode_id"].to_numpy())

        full = fitted(np.arange(len(fit)), np.full(len(fit), ""))
        point = binary_metrics(ye, full.score(Xe))["auroc"] if full.defined_ else np.nan
        au = np.full(draws, np.nan)
        t0 = time.perf_counter()
        for b in range(draws):
            reps = fcounts[b][f_code]                      # how often each fitting row's episode was drawn
            idx = np.repeat(np.arange(len(fit)), reps)
            rep = np.concatenate([np.arange(k) for k in reps]) if len(reps) else np.zeros(0, np.int64)
            m = fitted(idx, np.char.add("#", rep.astype(str)))
            if not m.defined_:
                continue
            au[b] = weighted_auroc_ap(ye, m.score(Xe), ecounts[b][e_code][None])[0][0]
        per = (time.perf_counter() - t0) / max(draws, 1)
        lo, hi = percentile_interval(au, level)
        rows.append({"monitor": kind, "layer": int(layer), "shift": shift, "variant": "failed", "auroc": point,
                     "refit_lo": lo, "refit_hi": hi, "valid": int(np.isfinite(au).sum()), "draws": draws,
                     "level": level, "resample": resample, "seconds_per_draw": per})
    return pd.DataFrame(rows)
