"""The nested added-value test: does X tell more than a clock that knows the task and the time?

One learner for everything (:func:`fit_logistic_cv`): an L2 logistic regression on standardised
features whose C is chosen by grouped cross-validation on the fitting rows (folds of whole
episodes, ``added_value.folds``; the C of ``added_value.Cs`` with the best mean ROC-AUC). It is
fitted per fold of the split, on the logistic probe's rows (the labelled subset: positives,
capped far negatives, :func:`earlywarn.analysis.labels.fit_subset`), twice for every X:

* **clock** — the task (one-hot over the fitting tasks) × a time basis (``added_value.degree``:
  1, s, …, s^degree with s = t / ``env.max_steps``): a separate polynomial in time per task;
* **clock + X** — the same columns and X: one layer's activations (every analysed layer), the
  robot state (``obsstate``'s features), the input-image features (``obsimage``'s), the policy's
  action (``action``'s) or an imported source's step features (``featprobe``'s); an X the traces
  do not record is left out.

With ``added_value.select_x`` (the default) X must earn its place on the fitting rows first:
where clock + X's best mean cross-validated ROC-AUC (the same grouped folds) is not above the
clock's, clock + X *is* the clock (X's weight chosen as 0), so a noise X costs nothing on the
evaluate rows and its Δ is 0, not the overfit's loss (without selection a noise layer scored up to
0.03 below the clock in the clock-only study). The fit records say which X were kept.

Both are scored on the fold's evaluate rows; the bootstrap engine
(:func:`earlywarn.analysis.bootstrap.interval_table`) then gives Δ = metric(clock + X) −
metric(clock) on shared draws, in step AUROC (``failed``), pooled time-matched ROC-AUC (``early``,
``tm1.00``) and within-task time-matched ROC-AUC (``wearly``, ``wtm1.00``: per task, then
averaged). X *adds* only where Δ's interval lies above 0.
"""
from __future__ import annotations

import logging
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.labels import fit_subset
from earlywarn.analysis.monitors import MONITORS, MonitorMeta
from earlywarn.analysis.observations import FeaturesUnavailable, clock_features

log = logging.getLogger(__name__)

#: the observation sources of X: name → the registered monitor whose features it reads
SOURCES = {"state": "obsstate", "image": "obsimage", "action": "action", "features": "featprobe"}
#: the variants the added-value table reports
VARIANTS = ("failed", "early", "tm1.00", "wearly", "wtm1.00")
CLOCK = "clock"
#: columns of :func:`added_value_scores` besides the score columns
META = ["fold", "partition", "episode_id", "shard", "row", "shift", "task_id", "seed", "reset_id", "success", "t",
        "tau", "y", "role", "keep", "t_min"]


def clock_basis(task: np.ndarray, t: np.ndarray, tasks: Sequence[float], max_steps: int, degree: int = 3) -> np.ndarray:
    """(n, len(tasks)·(degree + 1)): for each fitting task k, 1[task = k] · s^j, j = 0..degree,
    s = t / max_steps. A task not among ``tasks`` has all zeros (the intercept alone)."""
    s = np.asarray(t, np.float64) / float(max_steps)
    powers = np.column_stack([s ** j for j in range(int(degree) + 1)])
    task = np.asarray(task, np.float64)
    return np.hstack([(task == k)[:, None] * powers for k in tasks])


def column_name(x: str) -> str:
    """The score column of clock + X (``clock+L03``, ``clock+state``, …)."""
    return f"{CLOCK}+{x}"


def fit_logistic_cv(Z: np.ndarray, y: np.ndarray, groups: np.ndarray, Cs: Sequence[float], folds: int = 5,
                    max_iter: int = 1000):
    """``(model, C, mean, scale, cv_auc)``: a balanced L2 logistic regression on ``Z`` standardised
    (mean, scale of ``Z``), C the one of ``Cs`` with the best mean held-out ROC-AUC over grouped
    folds (``sklearn.model_selection.GroupKFold`` over ``groups``, the episodes; folds lacking a
    class are skipped; ties: the smallest C), ``cv_auc`` that mean (NaN without folds). None when
    ``y`` has one class."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import GroupKFold

    y = np.asarray(y).astype(int)
    if y.min(initial=1) == y.max(initial=0):
        return None
    mean = Z.mean(0)
    scale = Z.std(0)
    scale[scale == 0] = 1.0
    Zs = (Z - mean) / scale
    k = min(int(folds), len(np.unique(groups)))
    best, best_c = -np.inf, float(Cs[0])
    if k >= 2:
        for C in Cs:
            aucs = []
            for tr, te in GroupKFold(n_splits=k).split(Zs, y, groups):
                if y[tr].min() == y[tr].max() or y[te].min() == y[te].max():
                    continue
                m = LogisticRegression(C=float(C), class_weight="balanced", max_iter=max_iter).fit(Zs[tr], y[tr])
                aucs.append(roc_auc_score(y[te], m.decision_function(Zs[te])))
            if aucs and np.mean(aucs) > best + 1e-12:
                best, best_c = float(np.mean(aucs)), float(C)
    model = LogisticRegression(C=best_c, class_weight="balanced", max_iter=max_iter).fit(Zs, y)
    return model, best_c, mean, scale, (best if np.isfinite(best) else float("nan"))


def _grows(traces, rows: pd.DataFrame) -> np.ndarray:
    index = {str(p): i for i, p in enumerate(traces.paths)}
    return traces.offsets[rows["shard"].astype(str).map(index).to_numpy(int)] + rows["row"].to_numpy(np.int64)


def _sources(traces, cfg: Mapping, layers: Sequence[int]) -> dict:
    """{X name: features(grows) → (n, p) array} of every X the traces record."""
    out = {f"L{int(l):02d}": (lambda g, l=int(l): traces.gather(l, g, dtype=np.float64)) for l in layers}
    for name, kind in SOURCES.items():
        cls = MONITORS.get(kind)
        if cls is None or not cls.available(traces):
            continue
        mon = cls.from_config(MonitorMeta(), cfg)
        out[name] = (lambda g, mon=mon: mon.features(traces, g))
    return out


def added_value_scores(traces, labels: pd.DataFrame, split: Mapping, layers: Sequence[int], cfg: Mapping,
                       shift: str) -> tuple[pd.DataFrame, list[dict]]:
    """Per fold: the clock and every clock + X fitted on the fold's labelled subset, scored on its
    evaluate rows of ``shift`` (every step, the failure's included: the time-matched variants read
    them). Returns the score table (:data:`META` + ``clock`` + one ``clock+X`` column each; NaN
    where a model is undefined) and the fits' records (fold, X, C, rows, features)."""
    a = cfg["added_value"]
    max_steps = int(cfg["env"]["max_steps"])
    srcs = _sources(traces, cfg, layers)
    frames, fits = [], []
    for fold in split["folds"]:
        fit = labels[labels["episode_id"].isin(set(fold["fit"])) & labels["keep"].astype(bool)]
        sub = fit_subset(fit, None, cfg["labels"]["negative_cap"], cfg["labels"]["seed"])
        ev = labels[labels["episode_id"].isin(set(fold["evaluate"])) & (labels["shift"] == shift)
                    & (labels["role"] != "censored")].copy()
        tmin = {int(k): int(v) for k, v in (fold.get("tmin", split.get("tmin")) or {}).items()}
        ev["t_min"] = ev["task_id"].astype(int).map(tmin).fillna(
            int(fold.get("tmin_fallback", split.get("tmin_fallback")) or 0)).astype(np.int64)
        ev.insert(0, "partition", "evaluate")
        ev.insert(0, "fold", fold["name"])
        tasks = sorted(set(sub["task_id"].astype(float)))
        gf, ge = _grows(traces, sub), _grows(traces, ev)
        cf = clock_features(traces, gf)
        ce = clock_features(traces, ge)
        Bf = clock_basis(cf[:, 0], cf[:, 1], tasks, max_steps, a["degree"])
        Be = clock_basis(ce[:, 0], ce[:, 1], tasks, max_steps, a["degree"])
        y, groups = sub["y"].to_numpy(), sub["episode_id"].to_numpy()
        clock_cv = np.nan
        for name, Xf, Xe in [(CLOCK, Bf, Be)] + [(column_name(x), None, None) for x in srcs]:
            if Xf is None:
                x = name.split("+", 1)[1]
                try:
                    Xf = np.hstack([Bf, srcs[x](gf)])
                    Xe = np.hstack([Be, srcs[x](ge)])
                except FeaturesUnavailable as err:
                    log.warning("fold %s: %s left out: %s", fold["name"], name, err)
                    continue
            res = fit_logistic_cv(Xf, y, groups, a["Cs"], a["folds"], cfg["fit"]["max_iter"])
            if res is None:
                ev[name] = np.nan
                fits.append({"fold": fold["name"], "model": name, "C": np.nan, "rows": len(y), "p": Xf.shape[1],
                             "cv_auc": np.nan, "kept": False})
                continue
            model, C, mean, scale, cv = res
            kept = True
            if name == CLOCK:
                clock_cv = cv
            elif a["select_x"] and not cv > clock_cv:
                kept = False          # X did not beat the clock in cross-validation: its weight is 0
            ev[name] = model.decision_function((Xe - mean) / scale) if kept else ev[CLOCK].to_numpy()
            fits.append({"fold": fold["name"], "model": name, "C": C, "rows": len(y), "p": Xf.shape[1],
                         "cv_auc": cv, "kept": kept})
            log.info("fold %s: %s fitted on %d rows x %d features, C = %g, cv ROC-AUC %.4f%s", fold["name"], name,
                     len(y), Xf.shape[1], C, cv, "" if kept else " (not above the clock's: X left out)")
        frames.append(ev)
    scores = pd.concat(frames, ignore_index=True)
    return scores, fits


def added_value_table(traces, labels: pd.DataFrame, split: Mapping, layers: Sequence[int], cfg: Mapping,
                      protocol: str) -> tuple[pd.DataFrame, pd.DataFrame, list[dict]]:
    """(intervals, paired Δ of every clock + X against the clock, fit records) on the evaluate
    partition's ``fit.shift`` episodes (:func:`added_value_scores`, then
    :func:`earlywarn.analysis.bootstrap.interval_table` on :data:`VARIANTS`)."""
    from earlywarn.analysis.bootstrap import interval_table

    b = cfg["bootstrap"]
    scores, fits = added_value_scores(traces, labels, split, layers, cfg, cfg["fit"]["shift"])
    names = [c for c in scores.columns if c == CLOCK or c.startswith(CLOCK + "+")]

    def ident(c):
        x = c.split("+", 1)[1] if "+" in c else ""
        return (c, int(x[1:]) if x.startswith("L") else -1, c)
    cols = [ident(c) for c in names]
    pairs = [(c, cols[0]) for c in cols[1:]]
    tab, paired = interval_table(scores, b["draws"], b["level"], b["seed"], protocol, b["resample"],
                                 split.get("aggregate", "pool"), columns=cols, pairs=pairs, variants=VARIANTS)
    kept = pd.DataFrame(fits).groupby("model")["kept"].mean() if fits else pd.Series(dtype=float)
    paired["x_kept"] = paired["monitor"].map(kept).astype(float)   # share of folds whose X entered
    return tab, paired, fits
