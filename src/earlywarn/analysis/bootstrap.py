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


def within_task_draws(y: np.ndarray, scores: dict[str, np.ndarray], rows_ep: np.ndarray, counts: np.ndarray,
                      tasks: np.ndarray, chunk: int = 250) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """:func:`draw_metrics` within each task of ``tasks`` (n,) whose rows hold both classes, and
    per draw the mean over those tasks of the ones defined in it (a draw that loses a task's
    only failure leaves that task out of its mean; NaN where none is defined)."""
    y = np.asarray(y)
    tasks = np.asarray(tasks)
    per = {k: ([], []) for k in scores}
    for t in np.unique(tasks):
        m = tasks == t
        if y[m].min(initial=1) == y[m].max(initial=0):
            continue
        res = draw_metrics(y[m], {k: np.asarray(v)[m] for k, v in scores.items()}, rows_ep[m], counts, chunk)
        for k, (au, ap) in res.items():
            per[k][0].append(au)
            per[k][1].append(ap)
    B = counts.shape[0]
    out = {}
    with np.errstate(invalid="ignore"):
        import warnings as _w

        with _w.catch_warnings():
            _w.simplefilter("ignore", RuntimeWarning)          # all-NaN draws: mean of nothing
            for k, (aus, aps) in per.items():
                out[k] = ((np.nanmean(np.vstack(aus), axis=0), np.nanmean(np.vstack(aps), axis=0)) if aus
                          else (np.full(B, np.nan), np.full(B, np.nan)))
    return out


def _variant_draws(variant: str, r: pd.DataFrame, svec: dict, rows_ep: np.ndarray, counts: np.ndarray) -> dict:
    """The draws' metrics of ``variant`` (the within-task ones averaged over tasks)."""
    from earlywarn.analysis.evaluate import WITHIN_VARIANTS

    if variant in WITHIN_VARIANTS:
        return within_task_draws(r["y"].to_numpy(), svec, rows_ep, counts, r["task_id"].to_numpy())
    return draw_metrics(r["y"].to_numpy(), svec, rows_ep, counts)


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


def _pair_row(a: np.ndarray, b: np.ndarray, point_a: float, point_b: float, level: float,
              a_alt: np.ndarray | None = None, b_alt: np.ndarray | None = None) -> dict:
    """Δ = a − b on the data and over the draws: interval, one-sided p, its standard error and
    minimum detectable difference at 80 % power (:func:`detectable`); with ``a_alt``/``b_alt``
    (the other resampling's draws) also that interval (``delta_lo_alt``, ``delta_hi_alt``)."""
    d = a - b
    ok = np.isfinite(d)
    lo, hi = percentile_interval(d, level)
    se = float(np.std(d[ok], ddof=1)) if ok.sum() > 1 else np.nan
    out = {"auroc": point_a, "baseline_auroc": point_b, "delta": point_a - point_b, "delta_lo": lo, "delta_hi": hi,
           "p_one_sided": float((d[ok] <= 0).mean()) if ok.any() else np.nan, "valid": int(ok.sum()),
           "se": se, "mdd80": detectable(se, level)}
    if a_alt is not None:
        out["delta_lo_alt"], out["delta_hi_alt"] = percentile_interval(a_alt - b_alt, level)
    return out


#: the references every monitor is set beside in a replicate table's paired differences: the task's
#: failure rate (knows the task, not the time) and the step index (knows the time, not the task)
REFERENCES = ("taskrate", "stepindex")
#: the resampling reported beside the table's own (``resample_alt``): the other task level
BESIDE = {"stratified": "tasks", "tasks": "stratified", "episodes": None}


def interval_table(scores: pd.DataFrame, draws: int = 2000, level: float = 0.95, seed: int = 0, protocol: str = "",
                   resample: str = "stratified", aggregate: str = "pool", columns=None, pairs=None,
                   variants=None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The bootstrap stage's engine: intervals of every score column's metrics on the evaluate
    partition and paired differences, per shift, every column, variant and pair on the *same*
    draws.

    Parameters
    ----------
    scores : a score table (:func:`earlywarn.analysis.evaluate.score_split`).
    resample : the draws of the reported interval (:func:`design_counts`); the other task-level
        resampling (:data:`BESIDE`: ``stratified`` ↔ ``tasks``) is drawn too and its interval
        given beside (``*_alt`` columns, ``resample_alt``).
    aggregate : ``pool`` (the folds' evaluate rows pooled: one estimate, with task and seed
        point rows) or ``mean`` (the folds are replicates: each fold's metric on its own episodes,
        averaged; a draw resamples the distinct evaluated episodes once and every fold reads its
        counts; ``group = "fold"`` point rows).
    columns : [(monitor, layer, column)] (default :func:`monitor_columns`).
    pairs : [((monitor, layer, column), (baseline, layer, column))] (default: the headline
        monitors against every baseline, :func:`paired_columns`; with ``aggregate = "mean"`` every
        column against each of :data:`REFERENCES`).
    variants : default every variant (:data:`earlywarn.analysis.evaluate.ALL_VARIANTS`).

    Returns ``(table, paired)``: ``table``'s ``group = "episodes"`` rows hold the estimate and its
    intervals; ``paired`` per (shift, variant, pair) Δ on the data, its interval(s), one-sided
    p = P(Δ ≤ 0) over the draws (H1: the monitor beats the baseline), standard error and
    minimum detectable difference at 80 % power."""
    from earlywarn.analysis.evaluate import ALL_VARIANTS, variant_metrics, variant_rows

    ev = scores[scores["partition"] == "evaluate"]
    cols = list(columns) if columns is not None else monitor_columns(scores)
    names = [c for _, _, c in cols]
    if pairs is None:
        if aggregate == "mean":
            refs = [c for c in cols if c[0] in REFERENCES]
            pairs = [(c, r) for c in cols for r in refs if r[2] != c[2]]
        else:
            head, base = paired_columns(cols)
            pairs = [(h, b) for h in head for b in base]
    alt = BESIDE.get(resample)
    nan = np.full(draws, np.nan)
    rows, out_pairs = [], []
    for si, shift in enumerate(sorted(set(ev["shift"]))):
        sub = ev[ev["shift"] == shift]
        eps = sub.drop_duplicates("episode_id")[["episode_id", "task_id"]]
        counts = design_counts(eps["task_id"].to_numpy(), draws, np.random.default_rng([seed, si]), resample)
        counts_alt = (design_counts(eps["task_id"].to_numpy(), draws, np.random.default_rng([seed, si, 1]), alt)
                      if alt else None)
        pos = {e: i for i, e in enumerate(eps["episode_id"])}
        groups = ([(str(f), sub[sub["fold"] == f]) for f in dict.fromkeys(sub["fold"])] if aggregate == "mean"
                  else [("pooled", sub)])
        for variant in (variants or ALL_VARIANTS):
            point = {c: [] for c in names}
            drawn = {c: [] for c in names}
            drawn_alt = {c: [] for c in names}
            n_group = []
            for gname, g in groups:
                r = variant_rows(g, variant, names)
                n_group.append(r["episode_id"].nunique())
                svec = {c: r[c].to_numpy(float) for c in names}
                idx = r["episode_id"].map(pos).to_numpy(np.int64)
                res = _variant_draws(variant, r, svec, idx, counts) if len(r) else {}
                res_alt = _variant_draws(variant, r, svec, idx, counts_alt) if len(r) and alt else {}
                for kind, layer, c in cols:
                    m = variant_metrics(variant, r, c) if len(r) else {"auroc": np.nan, "auprc": np.nan,
                                                                       "prevalence": np.nan, "n_pos": 0, "n_neg": 0}
                    point[c].append(m)
                    drawn[c].append(res.get(c, (nan, nan)))
                    drawn_alt[c].append(res_alt.get(c, (nan, nan)))
                    base_row = {"protocol": protocol, "monitor": kind, "layer": layer, "shift": shift,
                                "variant": variant, "level": level, "draws": draws, "resample": resample}
                    if aggregate == "mean":
                        rows.append({**base_row, "group": "fold", "group_value": gname,
                                     "n_episodes": r["episode_id"].nunique(), **m})
                    else:
                        for gn, gcol in (("task", "task_id"), ("seed", "seed")):
                            for gv, gg in r.groupby(gcol):
                                rows.append({**base_row, "group": gn, "group_value": str(gv),
                                             "n_episodes": gg["episode_id"].nunique(),
                                             **variant_metrics(variant, gg, c)})
            n_eval = eps["episode_id"].nunique() if aggregate == "mean" else n_group[0]
            mean = {}
            for kind, layer, c in cols:
                au = np.mean([d[0] for d in drawn[c]], axis=0)
                ap = np.mean([d[1] for d in drawn[c]], axis=0)
                au_alt = np.mean([d[0] for d in drawn_alt[c]], axis=0)
                pm = {k: float(np.mean([m[k] for m in point[c]])) for k in ("auroc", "auprc", "prevalence")}
                pm.update({k: int(sum(m[k] for m in point[c])) for k in ("n_pos", "n_neg")})
                for k in ("n_tasks", "n_tasks_excluded"):
                    if k in point[c][0]:
                        pm[k] = float(np.mean([m[k] for m in point[c]]))
                mean[c] = (au, pm["auroc"], au_alt)
                lo, hi = percentile_interval(au, level)
                plo, phi = percentile_interval(ap, level)
                alo, ahi = percentile_interval(au_alt, level) if alt else (np.nan, np.nan)
                rows.append({"protocol": protocol, "monitor": kind, "layer": layer, "shift": shift, "variant": variant,
                             "level": level, "draws": draws, "resample": resample, "group": "episodes",
                             "group_value": "mean" if aggregate == "mean" else "all", "n_episodes": n_eval,
                             "n_folds": len(groups), **pm, "auroc_lo": lo, "auroc_hi": hi, "auprc_lo": plo,
                             "auprc_hi": phi, "valid": int(np.isfinite(au).sum()), "resample_alt": alt or "",
                             "auroc_lo_alt": alo, "auroc_hi_alt": ahi})
            for (hk, hl, hc), (bk, bl, bc) in pairs:
                a, pa, a_alt = mean[hc]
                b, pb, b_alt = mean[bc]
                out_pairs.append({"protocol": protocol, "shift": shift, "variant": variant, "monitor": hk, "layer": hl,
                                  "baseline": bk, "baseline_layer": bl,
                                  **_pair_row(a, b, pa, pb, level, a_alt if alt else None, b_alt if alt else None),
                                  "n_episodes": n_eval, "level": level, "draws": draws, "resample": resample,
                                  "resample_alt": alt or ""})
    return pd.DataFrame(rows), pd.DataFrame(out_pairs)


def replicate_table(scores: pd.DataFrame, draws: int = 2000, level: float = 0.95, seed: int = 0, protocol: str = "",
                    resample: str = "stratified", **kw) -> tuple[pd.DataFrame, pd.DataFrame]:
    """:func:`interval_table` for a split whose folds are replicates (``aggregate = "mean"``: the
    seen / unseen protocols' seeds, :mod:`earlywarn.analysis.splits`): every number is the mean
    over the folds of the fold's metric on its own evaluate episodes; the paired differences set
    every column beside each of :data:`REFERENCES`."""
    return interval_table(scores, draws, level, seed, protocol, resample, "mean", **kw)


def bootstrap_table(scores: pd.DataFrame, draws: int = 2000, level: float = 0.95, seed: int = 0,
                    protocol: str = "", resample: str = "stratified", aggregate: str = "pool",
                    **kw) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The bootstrap stage's call (:func:`interval_table`): the folds pooled (``aggregate =
    "pool"``, with task and seed point rows and the headline monitors paired with every baseline)
    or averaged as replicates (``"mean"``, :func:`replicate_table`)."""
    return interval_table(scores, draws, level, seed, protocol, resample, aggregate, **kw)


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
