"""Per-step scores of every monitor and AUROC/AUPRC (scikit-learn) over labelled steps.

Variants
--------
* ``failed`` (main): the labelled steps (t ≤ τ) of failed episodes of one shift;
* ``with_successes``: the same plus every step of that shift's successful episodes (negatives);
* ``episode``: one row per episode of that shift, failed or successful, scored by the maximum
  of its step scores over its kept steps (for a failed episode the steps before τ, never after),
  labelled 1 iff the episode failed. Biased by length: a failed episode is cut at τ, a
  successful one runs whole;
* ``tm0.10`` … ``tm1.00`` (**time-matched**, as SAFE reports on LIBERO): every episode of that
  shift, failed or successful, scored by the running maximum of its step scores up to
  ``t_q = round((T_min − 1)·q)``, T_min its task's shortest successful episode in the fitting
  collection (the split's ``tmin``; the score table's ``t_min``), labelled 1 iff it failed; every
  step up to t_q counts, the failure's steps included (nothing here looks at τ). Failed and
  successful episodes are compared at the same time, so a clock cannot separate them;
* ``early``: the same at q = 0.25 (the first quarter of T_min; SAFE's time quantile, not
  ActProbe's cutoff);
* ``actprobe`` (ActProbe's early-detection ROC-AUC, its code's ``taskmax`` cutoff): every episode
  scored by the maximum of its step scores at t < c = min(⌈0.25 · L_task⌉, its own length),
  L_task the longest episode of its task among the rows evaluated (the test split); labelled 1
  iff it failed. The cutoff reads the evaluated episodes' lengths, as ActProbe's does;
* ``wtm0.10`` … ``wtm1.00``, ``wearly`` (**within-task** time-matched): the same episode rows,
  but the ROC-AUC is computed within each task that has failed and successful episodes and
  averaged over those tasks (:func:`within_task_metrics`; the tasks left out are counted). A
  score that only knows the task (its failure rate) is at 0.5 here; the pooled variants reward it
  wherever tasks differ in difficulty.

Score columns: ``{kind}_L{layer}`` for a layer monitor, ``{kind}`` for an observation monitor
(``source`` ``state``/``image``, layer -1), ``disagreement`` from the trace. A monitor with
``running = "max"`` gets the max-so-far of its step scores within each episode (causal: step t
sees steps ≤ t only).

A metric is undefined (NaN in data files, ``--`` in tables) when the rows hold only one class or
the monitor is undefined; the positive prevalence (AUPRC's chance level) is reported beside it.
Transfer = the monitors fitted on ``fit.shift`` scored on the other shifts without refitting.
"""
from __future__ import annotations

import logging
from typing import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.labels import eval_rows
from earlywarn.analysis.monitors import MONITORS, Monitor
from earlywarn.analysis.observations import FeaturesUnavailable

log = logging.getLogger(__name__)

#: step-level variants (rows = labelled steps)
VARIANTS = ("failed", "with_successes")
#: the episode-level variant (rows = episodes, score = max over the kept steps)
EPISODE = "episode"
#: the time-matched variants (rows = episodes, score = running max up to t_q): {variant: q}
QUANTILES = tuple(round(0.1 * i, 1) for i in range(1, 11))
EARLY = "early"
TIME_VARIANTS = {**{f"tm{q:.2f}": q for q in QUANTILES}, EARLY: 0.25}
#: ActProbe's early-detection variant (rows = episodes, score = max over its first quarter)
ACTPROBE = "actprobe"
ACTPROBE_Q = 0.25
#: the within-task versions of the time-matched variants (``w`` + the variant): the ROC-AUC within
#: each task that has failed and successful episodes, averaged over those tasks
WITHIN_VARIANTS = {f"w{v}": v for v in TIME_VARIANTS}
#: every variant, in table order
ALL_VARIANTS = VARIANTS + (EPISODE,) + tuple(TIME_VARIANTS) + (ACTPROBE,) + tuple(WITHIN_VARIANTS)
#: scores read from the trace itself (not fitted), with their display names; layer -1
TRACE_SCORES = {"disagreement": "Action disagreement"}
META_COLS = ["fold", "partition", "episode_id", "shard", "row", "shift", "task_id", "seed",
             "reset_id", "success", "t", "tau", "y", "role", "keep"]


def score_col(kind: str, layer: int) -> str:
    """The score column of monitor ``kind`` at ``layer`` (just ``kind`` for an observation monitor)."""
    if kind in MONITORS and MONITORS[kind].source != "layer":
        return kind
    return f"{kind}_L{int(layer):02d}"


def episode_rows(rows: pd.DataFrame, cols: Sequence[str], carry: Sequence[str] = ()) -> pd.DataFrame:
    """One row per (fold, episode) of step rows ``rows``: ``y`` = 1 iff the episode failed, each
    column of ``cols`` = the maximum of its step scores (NaN if any of them is NaN), and the
    episode's ``task_id``, ``seed``, ``episode_id`` (and its first value of each ``carry``
    column)."""
    keys = ["fold", "episode_id"] if "fold" in rows.columns else ["episode_id"]
    g = rows.groupby(keys, sort=True)
    out = g[["task_id", "seed", "success", *carry]].first()
    for c in cols:
        v = rows[c].astype(float)
        mx = v.groupby([rows[k] for k in keys], sort=True).max()
        bad = v.isna().groupby([rows[k] for k in keys], sort=True).any()
        out[c] = mx.where(~bad)
    out["y"] = (~out["success"].astype(bool)).astype(np.int8)
    return out.reset_index()


def time_matched_rows(rows: pd.DataFrame, cols: Sequence[str], q: float) -> pd.DataFrame:
    """One row per (fold, episode) of step rows ``rows`` (every step, the failure's included):
    each column of ``cols`` = the maximum of the step scores at t ≤ t_q = round((t_min − 1)·q)
    (NaN if one of them is NaN), ``t_q``, ``y`` = 1 iff the episode failed, its ``task_id``,
    ``seed``, ``episode_id``."""
    tq = np.round((rows["t_min"].to_numpy(np.float64) - 1.0) * float(q))
    keep = rows["t"].to_numpy(np.float64) <= tq
    return episode_rows(rows[keep].assign(t_q=tq[keep]), cols, carry=("t_q",))


def actprobe_rows(rows: pd.DataFrame, cols: Sequence[str], q: float = ACTPROBE_Q) -> pd.DataFrame:
    """One row per (fold, episode) of step rows ``rows`` (every step of each episode): each
    column of ``cols`` = the maximum of the step scores at t < c, c = min(⌈q · L⌉, the episode's
    length), L the longest episode of its task (and fold) among ``rows``; ``cutoff`` = c, ``y`` = 1
    iff the episode failed (ActProbe's early-detection score, its ``taskmax`` mode)."""
    keys = ["fold"] if "fold" in rows.columns else []
    length = rows.groupby(keys + ["episode_id"], sort=False)["t"].transform("max").to_numpy(np.int64) + 1
    longest = pd.Series(length, index=rows.index).groupby([rows[k] for k in keys + ["task_id"]],
                                                           sort=False).transform("max").to_numpy(np.int64)
    cut = np.minimum(np.ceil(float(q) * longest - 1e-9).astype(np.int64), length)
    cut = np.maximum(cut, 1)
    keep = rows["t"].to_numpy(np.int64) < cut
    return episode_rows(rows[keep].assign(cutoff=cut[keep]), cols, carry=("cutoff",))


def variant_rows(rows: pd.DataFrame, variant: str, cols: Sequence[str]) -> pd.DataFrame:
    """The rows a metric of ``variant`` (module docstring) is computed on, from the score rows
    of one shift: labelled steps (``failed``, ``with_successes``) or one row per episode
    (``episode``, the time-matched ones)."""
    if variant in VARIANTS:
        return eval_rows(rows, with_successes=(variant == "with_successes"))
    if variant == EPISODE:
        return episode_rows(eval_rows(rows, with_successes=True), cols)
    if variant in TIME_VARIANTS:
        return time_matched_rows(rows, cols, TIME_VARIANTS[variant])
    if variant in WITHIN_VARIANTS:
        return time_matched_rows(rows, cols, TIME_VARIANTS[WITHIN_VARIANTS[variant]])
    if variant == ACTPROBE:
        return actprobe_rows(rows, cols)
    raise ValueError(f"evaluate: variant {variant!r} is not known (allowed: {', '.join(ALL_VARIANTS)})")


def _running_max(df: pd.DataFrame, col: str) -> pd.Series:
    """Max-so-far of ``df[col]`` within each (fold, partition, episode), in t order."""
    order = df.sort_values(["fold", "partition", "episode_id", "t"], kind="stable")
    return order.groupby(["fold", "partition", "episode_id"], sort=False)[col].cummax().reindex(df.index)


def binary_metrics(y: np.ndarray, s: np.ndarray) -> dict:
    """AUROC, AUPRC (average precision) and prevalence of scores ``s`` (n,) for labels ``y``
    (n,) in {0,1}; NaN where undefined (one class only, or a non-finite score)."""
    from sklearn.metrics import average_precision_score, roc_auc_score

    y = np.asarray(y).astype(int)
    s = np.asarray(s, dtype=float)
    n_pos = int(y.sum())
    n = int(len(y))
    out = {"n_pos": n_pos, "n_neg": n - n_pos, "prevalence": n_pos / n if n else np.nan,
           "auroc": np.nan, "auprc": np.nan}
    if n_pos == 0 or n_pos == n or not np.all(np.isfinite(s)):
        return out
    out["auroc"] = float(roc_auc_score(y, s))
    out["auprc"] = float(average_precision_score(y, s))
    return out


def within_task_metrics(y: np.ndarray, s: np.ndarray, tasks: np.ndarray) -> dict:
    """AUROC and AUPRC within each task of ``tasks`` (n,) whose rows hold both classes, averaged
    over those tasks; ``n_tasks`` (averaged over) and ``n_tasks_excluded`` (one class only),
    ``n_pos``/``n_neg``/``prevalence`` over all rows. NaN where no task qualifies or a score
    is not finite."""
    y = np.asarray(y).astype(int)
    s = np.asarray(s, dtype=float)
    tasks = np.asarray(tasks)
    au, ap, excluded = [], [], 0
    for t in np.unique(tasks):
        m = tasks == t
        r = binary_metrics(y[m], s[m])
        if r["n_pos"] == 0 or r["n_neg"] == 0:
            excluded += 1
            continue
        au.append(r["auroc"])
        ap.append(r["auprc"])
    n_pos = int(y.sum())
    ok = bool(au) and all(np.isfinite(au))
    return {"n_pos": n_pos, "n_neg": int(len(y) - n_pos), "prevalence": n_pos / len(y) if len(y) else np.nan,
            "auroc": float(np.mean(au)) if ok else np.nan, "auprc": float(np.mean(ap)) if ok else np.nan,
            "n_tasks": len(au), "n_tasks_excluded": excluded}


def variant_metrics(variant: str, r: pd.DataFrame, col: str) -> dict:
    """The metrics of ``variant`` on its rows ``r`` (:func:`variant_rows`) for score column ``col``."""
    if variant in WITHIN_VARIANTS:
        return within_task_metrics(r["y"].to_numpy(), r[col].to_numpy(), r["task_id"].to_numpy())
    return binary_metrics(r["y"].to_numpy(), r[col].to_numpy())


def score_rows(traces, layer: int, grows: np.ndarray, monitors: Sequence[Monitor],
               chunk: int | None = None) -> dict[int, np.ndarray]:
    """Scores of every monitor in ``monitors`` (all of ``layer``) on global rows ``grows``,
    reading each activation chunk once. Returns {index in monitors: scores (len(grows),)}."""
    for m in monitors:
        m.check_compatible(traces.site, layer, traces.d, traces.policy)
    out = {i: np.full(len(grows), np.nan) for i in range(len(monitors))}
    live = [i for i, m in enumerate(monitors) if m.defined_]
    if not live or not len(grows):
        return out
    for pos, block in traces.rows(layer, grows).iter_blocks(chunk):
        for i in live:
            out[i][pos] = monitors[i].score(block)
    return out


def score_split(traces, labels: pd.DataFrame, split: Mapping, monitors: Sequence[Monitor],
                layers: Iterable[int], progress: bool = False) -> pd.DataFrame:
    """The score table of one protocol: one row per (fold, partition, step), the label columns
    (``keep`` false from the failure on: every step-level metric, the warning replay and the
    conformal band leave those rows out; the time-matched metrics, which never look at τ,
    score every step up to their time), ``t_min`` (the task's shortest successful fitting
    episode, the split's ``tmin``), one column per monitor (``direction_L08``, ``logistic_L08``,
    ...) and ``disagreement`` (NaN when the traces have none).

    ``labels`` holds the label rows of every episode of the calibrate/evaluate partitions with
    ``shard`` = shard path (as in :attr:`traces.paths`).
    """
    index = {str(p): i for i, p in enumerate(traces.paths)}
    frames = []
    for fold in split["folds"]:
        # the fold's own T_min where it has one (the seen/unseen folds), else the split's
        tmin = {int(k): int(v) for k, v in (fold.get("tmin", split.get("tmin")) or {}).items()}
        fallback = int(fold.get("tmin_fallback", split.get("tmin_fallback")) or 0)
        for part in ("calibrate", "evaluate"):
            lab = labels[labels["episode_id"].isin(set(fold[part])) & (labels["role"] != "censored")]
            f = lab.copy()
            f.insert(0, "partition", part)
            f.insert(0, "fold", fold["name"])
            f["t_min"] = f["task_id"].astype(int).map(tmin).fillna(fallback).astype(np.int64)
            frames.append(f)
    df = pd.concat(frames, ignore_index=True)
    sidx = df["shard"].map(index)
    if sidx.isna().any():
        raise ValueError(f"evaluate: label rows of shard {df['shard'][sidx.isna()].iloc[0]!r} not in traces")
    grows = traces.offsets[sidx.to_numpy(int)] + df["row"].to_numpy(np.int64)
    # disagreement, read from the trace when present
    if "disagreement" in traces.steps.columns:
        dis = traces.steps.set_index("grow")["disagreement"].astype(float)
        df["disagreement"] = dis.reindex(grows).to_numpy()
    else:
        df["disagreement"] = np.nan
    # score each distinct row once per layer
    uniq, inv = np.unique(grows, return_inverse=True)
    layers = list(layers)
    it = layers
    if progress:
        from tqdm import tqdm
        it = tqdm(layers, desc="score layers", unit="layer")
    for layer in it:
        mons = [m for m in monitors if m.source == "layer" and int(m.meta.layer) == int(layer)]
        scores = score_rows(traces, layer, uniq, mons)
        for kind in dict.fromkeys(m.kind for m in mons):
            col = np.full(len(df), np.nan)
            for i, m in enumerate(mons):
                if m.kind != kind:
                    continue
                sel = (df["fold"] == m.meta.fold).to_numpy()
                col[sel] = scores[i][inv[sel]]
            df[score_col(kind, layer)] = col
    # observation monitors: their features read once for every distinct row
    obs = [m for m in monitors if m.source != "layer"]
    for kind in dict.fromkeys(m.kind for m in obs):
        mons = [m for m in obs if m.kind == kind]
        col = np.full(len(df), np.nan)
        live = [m for m in mons if m.defined_]
        if live:
            try:
                F = live[0].features(traces, uniq)
            except FeaturesUnavailable as err:
                log.warning("%s: no scores: %s", kind, err)
                F = None
            for m in live if F is not None else []:
                sel = (df["fold"] == m.meta.fold).to_numpy()
                col[sel] = m.score(F[inv[sel]])
        df[score_col(kind, -1)] = col
    done = set()
    for m in monitors:
        c = score_col(m.kind, m.meta.layer)
        if m.running == "max" and c in df.columns and c not in done:
            df[c] = _running_max(df, c).to_numpy()
            done.add(c)
    return df


def monitor_columns(scores: pd.DataFrame) -> list[tuple[str, int, str]]:
    """(monitor, layer, column) of every score column: the registered monitors' ``{kind}_L{layer}``
    columns in table order, then the trace scores (:data:`TRACE_SCORES`, layer -1)."""
    out = []
    for c in scores.columns:
        kind, _, layer = c.partition("_L")
        if kind in MONITORS and layer.isdigit():
            out.append((kind, int(layer), c))
        elif c in MONITORS and MONITORS[c].source != "layer":
            out.append((c, -1, c))
    out += [(name, -1, name) for name in TRACE_SCORES if name in scores.columns]
    return out


def metrics_table(scores: pd.DataFrame, protocol: str = "", aggregate: str = "pool") -> pd.DataFrame:
    """AUROC/AUPRC/prevalence of every monitor column on the evaluate partition.

    One row per (fold, monitor, layer, shift, variant); with more than one fold also
    ``fold = "pooled"`` (the folds' rows pooled) or, with ``aggregate = "mean"`` (folds that are
    replicates: the seen / unseen seeds), ``fold = "mean"`` (the mean of the folds' metrics and
    counts).
    """
    ev = scores[scores["partition"] == "evaluate"]
    folds = list(dict.fromkeys(ev["fold"]))
    groups = [(f, ev[ev["fold"] == f]) for f in folds]
    if len(folds) > 1 and aggregate != "mean":
        groups.append(("pooled", ev))
    cols = monitor_columns(scores)
    names = [c for _, _, c in cols]
    rows = []
    for fold, part in groups:
        for shift in sorted(set(part["shift"])):
            sub = part[part["shift"] == shift]
            for variant in ALL_VARIANTS:
                r = variant_rows(sub, variant, names)
                n_eps = r["episode_id"].nunique()
                n_failed = r.loc[~r["success"].astype(bool), "episode_id"].nunique()
                for kind, layer, col in cols:
                    m = variant_metrics(variant, r, col)
                    rows.append({"protocol": protocol, "fold": fold, "monitor": kind, "layer": layer,
                                 "shift": shift, "variant": variant, "n_episodes": n_eps,
                                 "n_failed": n_failed, **m})
    out = pd.DataFrame(rows)
    if aggregate == "mean" and len(out):
        keys = ["protocol", "monitor", "layer", "shift", "variant"]
        mean = out.groupby(keys, sort=False, dropna=False)[["n_episodes", "n_failed", "n_pos", "n_neg", "prevalence",
                                                            "auroc", "auprc"]].mean().reset_index()
        out = pd.concat([out, mean.assign(fold="mean")[out.columns]], ignore_index=True)
    return out
