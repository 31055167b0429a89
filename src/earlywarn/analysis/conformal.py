"""Functional conformal warning band: a time-varying threshold calibrated on successful episodes.

The band follows the split-conformal construction for functional data of Diquigiovanni,
Fontana & Vantini (2022, "Conformal prediction bands for multivariate functional data",
J. Multivariate Anal. 189), in the one-sided form used for robot failure detection by SAFE
(Gu et al. 2025) and FAIL-Detect (Xu et al. 2025):

1. the calibration collection's *successful clean* episodes of a fold (the calibrate partition
   of :mod:`earlywarn.analysis.splits`, the same episodes the percentile controller of
   :mod:`earlywarn.analysis.warnings` is calibrated on, restricted to successes) are split at
   random (seeded) into a *fit* part, share ``fit_fraction``, and a *calibration* part;
2. on the fit part: the mean μ(t) and standard deviation σ(t) (the modulation function) of the
   per-step score at each step t, over the episodes still running at t; optionally smoothed by
   a centred moving average of ``smooth`` steps; where fewer than ``min_episodes`` fit episodes
   run (past the longest ones) μ and σ hold their last defined value; σ(t) is floored at
   ``sigma_floor`` times the spread (standard deviation) of all the fit part's scores, so that a
   step where the few fit episodes happen to agree cannot blow the standardised score up (with
   no floor the band ran at 5–25 over a probe score in [0, 1]);
3. on the calibration part (n episodes): the nonconformity of episode i is
   R_i = max_t (s_i(t) − μ(t)) / σ(t) over its kept steps, and for each α
   c_α = the ⌈(n + 1)(1 − α)⌉-th smallest R_i (+∞ when that rank exceeds n: fewer than
   :func:`min_calibration` episodes cannot calibrate that α, and the tables say so);
4. the band is b_α(t) = μ(t) + c_α σ(t); an episode is *flagged* at the first step whose score
   is > b_α(t) (strictly; NaN never crosses).

Guarantee: if the calibration-part episodes and a new successful episode are exchangeable
(i.i.d. episodes of one distribution), P(the new episode is flagged) = P(R_new > c_α) ≤ α,
for every n, over its whole length (a simultaneous band, not a per-step one); with
continuous scores it equals 1 − ⌈(n + 1)(1 − α)⌉ / (n + 1). Nothing is promised for shifted
or failed episodes: that is what the evaluation measures.

Episode outcomes (evaluation partition, per shift; the same for the percentile controller,
whose "flag" is its first warning onset):

* post-failure steps are never scored (they are excluded everywhere, flaw 7: from the failure's
  onset τ on, or after τ with ``labels.tau: confirm``), so a failed episode is a **true
  positive** iff it is flagged at a scored step t ≤ τ; TPR is over failed episodes with a failure time
  (censored ones, aborted before any event, are left out);
* a successful episode is a **true negative** iff it is never flagged; TNR over successes;
* balanced accuracy = (TPR + TNR) / 2;
* normalised detection time = t₁ / τ (t₁ = the first flag; τ ≥ 1 assumed, τ = 0 counts as
  t₁ / 1), averaged over detected failed episodes: 0 = flagged at the start, 1 = at τ;
* early = share of failed episodes whose first flag lies before τ − W (W = window_factor · K):
  counted as detections here, but false alarms in the controller's lead-time accounting
  (flaw 6).
"""
from __future__ import annotations

import math
import warnings as _warnings
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.analysis.warnings import calibrate_threshold, replay

#: columns of the per-example trace table (:func:`example_traces`)
TRACE_COLUMNS = ["fold", "episode_id", "task_id", "shift", "success", "tau", "t", "monitor", "layer", "score",
                 "p95", "p95_active", "p95_onset", "alpha", "band", "flag"]


def conformal_rank(n: int, alpha: float) -> int:
    """The rank k = ⌈(n + 1)(1 − α)⌉ of the finite-sample-corrected conformal quantile among
    n calibration scores (k > n: the quantile is +∞). Computed in exact rational arithmetic
    where α is a short decimal (0.1, 0.05, ...), so (n + 1)(1 − α) that is an integer is not
    pushed up by rounding."""
    from fractions import Fraction

    if not 0 < alpha < 1:
        raise ValueError(f"conformal: alpha = {alpha} must lie in (0, 1)")
    a = Fraction(str(float(alpha)))
    return int(math.ceil((int(n) + 1) * (1 - a)))


def min_calibration(alpha: float) -> int:
    """The fewest calibration episodes n for which c_α is finite (⌈(n + 1)(1 − α)⌉ ≤ n)."""
    n = 1
    while conformal_rank(n, alpha) > n:
        n += 1
    return n


def conformal_quantile(scores: np.ndarray, alpha: float) -> float:
    """The ⌈(n + 1)(1 − α)⌉-th smallest of ``scores`` (n,) (+∞ when the rank exceeds n; NaN
    when ``scores`` is empty). P(a new exchangeable score > it) ≤ α."""
    s = np.sort(np.asarray(scores, dtype=float))
    n = len(s)
    if n == 0:
        return float("nan")
    k = conformal_rank(n, alpha)
    return float("inf") if k > n else float(s[k - 1])


def episode_matrix(frame: pd.DataFrame, score: str, ids: Sequence[str] | None = None,
                   length: int | None = None) -> tuple[list[str], np.ndarray]:
    """Per-episode score curves of ``frame`` (rows with ``episode_id``, integer ``t`` ≥ 0 and
    the ``score`` column) as a NaN-padded matrix.

    Returns
    -------
    ids : the episode ids (sorted, or ``ids`` in its order).
    S : (n_episodes, T) float64; ``S[i, t]`` = score of episode i at step t (NaN where it has no
        kept step t). T = ``length`` or 1 + the largest t.
    """
    if ids is None:
        ids = sorted(set(frame["episode_id"].astype(str)))
    ids = [str(i) for i in ids]
    t = frame["t"].to_numpy(np.int64) if len(frame) else np.zeros(0, np.int64)
    T = int(length) if length is not None else (int(t.max()) + 1 if len(t) else 0)
    S = np.full((len(ids), T), np.nan)
    if len(frame):
        pos = pd.Index(ids).get_indexer(frame["episode_id"].astype(str))
        ok = (pos >= 0) & (t < T)
        S[pos[ok], t[ok]] = frame[score].to_numpy(float)[ok]
    return ids, S


def _moving_average(x: np.ndarray, w: int) -> np.ndarray:
    """Centred moving average over the finite values of ``x`` (T,), window ``w`` (odd or even)."""
    if w <= 1 or not len(x):
        return x.copy()
    fin = np.isfinite(x)
    v = np.where(fin, x, 0.0)
    k = np.ones(int(w))
    num = np.convolve(v, k, mode="same")
    den = np.convolve(fin.astype(float), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    out[~fin] = np.nan
    return out


def _hold_last(x: np.ndarray) -> np.ndarray:
    """Forward-fill NaNs of ``x`` (T,) with the last finite value (leading NaNs: the first one)."""
    x = x.copy()
    fin = np.flatnonzero(np.isfinite(x))
    if not len(fin):
        return x
    idx = np.maximum.accumulate(np.where(np.isfinite(x), np.arange(len(x)), -1))
    x[idx >= 0] = x[idx[idx >= 0]]
    x[: fin[0]] = x[fin[0]]
    return x


@dataclass
class Band:
    """A fitted functional band: μ (T,), σ (T,), {α: c_α}; see the module docstring."""

    mu: np.ndarray
    sigma: np.ndarray
    c: dict = field(default_factory=dict)
    n_fit: int = 0
    n_cal: int = 0

    @property
    def defined(self) -> bool:
        return bool(len(self.mu)) and bool(np.isfinite(self.mu).any())

    def _extend(self, x: np.ndarray, T: int) -> np.ndarray:
        if T <= len(x):
            return x[:T]
        return np.r_[x, np.full(T - len(x), x[-1] if len(x) else np.nan)]

    def threshold(self, alpha: float, T: int) -> np.ndarray:
        """b_α(t) for t = 0 … T−1 (μ, σ held at their last value past the fitted range; +∞
        everywhere when c_α is; NaN when the band is undefined)."""
        c = float(self.c.get(float(alpha), np.nan))
        if not self.defined or np.isnan(c):
            return np.full(T, np.nan)
        if c == np.inf:
            return np.full(T, np.inf)
        return self._extend(self.mu, T) + c * self._extend(self.sigma, T)

    def nonconformity(self, S: np.ndarray) -> np.ndarray:
        """R_i = max_t (S[i, t] − μ(t)) / σ(t) over finite entries of each row of ``S`` (n, T)
        (−∞ for a row with none)."""
        S = np.atleast_2d(np.asarray(S, float))
        T = S.shape[1]
        z = (S - self._extend(self.mu, T)) / self._extend(self.sigma, T)
        z = np.where(np.isfinite(z), z, -np.inf)
        return z.max(axis=1) if T else np.full(len(S), -np.inf)

    def first_flag(self, S: np.ndarray, alpha: float) -> np.ndarray:
        """Index of the first step of each row of ``S`` (n, T) whose score is > b_α(t); −1 if
        none (NaN scores and an undefined band never cross)."""
        S = np.atleast_2d(np.asarray(S, float))
        b = self.threshold(alpha, S.shape[1])
        with np.errstate(invalid="ignore"):
            cross = np.isfinite(S) & np.isfinite(b)[None, :] & (S > b[None, :])
        return np.where(cross.any(axis=1), cross.argmax(axis=1), -1)


def fit_band(S: np.ndarray, alphas: Iterable[float], fit_fraction: float = 0.5, seed: int = 0,
             smooth: int = 9, min_episodes: int = 5, sigma_floor: float = 0.25) -> Band:
    """Fit the band on successful calibration episodes.

    Parameters
    ----------
    S : (n, T) score curves of the successful calibration episodes (:func:`episode_matrix`).
    alphas : miscoverage levels α ∈ (0, 1).
    fit_fraction : share of the episodes (at least one, and at least one left) that fit μ, σ.
    seed : seed of the random fit/calibration split.
    smooth : window (steps) of the centred moving average applied to μ and σ (1: none).
    min_episodes : μ(t), σ(t) need this many fit episodes running at t (capped at the fit
        part's size); elsewhere they hold their last value.
    sigma_floor : σ(t) ≥ this × the standard deviation of every score of the fit part.

    Returns
    -------
    :class:`Band`; undefined (NaN μ, NaN c) with fewer than two episodes.
    """
    S = np.atleast_2d(np.asarray(S, float))
    n, T = S.shape if S.size else (len(S), 0)
    alphas = [float(a) for a in alphas]
    if n < 2 or T == 0:
        return Band(np.full(T, np.nan), np.full(T, np.nan), {a: np.nan for a in alphas}, 0, 0)
    perm = np.random.default_rng(seed).permutation(n)
    n_fit = min(max(1, int(round(fit_fraction * n))), n - 1)
    F, C = S[np.sort(perm[:n_fit])], S[np.sort(perm[n_fit:])]
    alive = np.isfinite(F).sum(axis=0)
    need = max(1, min(int(min_episodes), n_fit))
    with np.errstate(invalid="ignore", divide="ignore"), _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN columns past the longest episode
        mu = np.where(alive >= need, np.nanmean(F, axis=0), np.nan)
        sd = np.where(alive >= need, np.nanstd(F, axis=0), np.nan)
    mu, sd = _moving_average(mu, smooth), _moving_average(sd, smooth)
    mu, sd = _hold_last(mu), _hold_last(sd)
    spread = float(np.nanstd(F)) if np.isfinite(F).any() else 0.0
    floor = float(sigma_floor) * spread if spread > 0 else 1.0
    sd = np.where(np.isfinite(sd), np.maximum(sd, floor), np.nan)
    band = Band(mu, sd, {}, n_fit, n - n_fit)
    R = band.nonconformity(C)
    band.c = {a: conformal_quantile(R, a) for a in alphas}
    return band


def outcomes(first_t: np.ndarray, success: np.ndarray, tau: np.ndarray, window: float,
             length: np.ndarray | None = None) -> dict:
    """TPR, TNR, balanced accuracy, normalised detection time and early share of episodes with
    first flag step ``first_t`` (n,) (−1 or NaN: never flagged), ``success`` (n,) and failure
    step ``tau`` (n,) (NaN for successes and censored failures). See the module docstring.

    Also the field's counting (``EVALUATION.md``), which needs no τ: ``tpr_any`` = failed
    episodes flagged anywhere among their scored steps / every failed episode, ``bal_acc_any``
    = (tpr_any + TNR) / 2, ``det_time_len`` = first flag / ``length`` (the episode's scored steps)
    over the flagged failed episodes. With τ (rollouts, ``post_failure: exclude``) the scored
    steps end before τ, so tpr_any equals TPR; an outcome-only source has only these."""
    ft = np.asarray(first_t, float)
    ft = np.where(ft >= 0, ft, np.nan)
    success = np.asarray(success, bool)
    tau = np.asarray(tau, float)
    failed = ~success & np.isfinite(tau)
    flagged = np.isfinite(ft)
    det = failed & flagged & (ft <= tau)
    n_f, n_s = int(failed.sum()), int(success.sum())
    tpr = det.sum() / n_f if n_f else np.nan
    tnr = (success & ~flagged).sum() / n_s if n_s else np.nan
    norm = ft[det] / np.maximum(tau[det], 1.0)
    fail_all = ~success
    n_fa = int(fail_all.sum())
    hit = fail_all & flagged
    tpr_any = hit.sum() / n_fa if n_fa else np.nan
    ln = np.asarray(length, float) if length is not None else np.full(len(ft), np.nan)
    by_len = ft[hit] / np.maximum(ln[hit], 1.0)
    return {"n_failed_all": n_fa, "tpr_any": float(tpr_any),
            "bal_acc_any": float((tpr_any + tnr) / 2) if n_fa and n_s else np.nan,
            "det_time_len": float(by_len.mean()) if len(by_len) and np.isfinite(by_len).all() else np.nan,
            "n_failed": n_f, "n_success": n_s, "tpr": float(tpr), "tnr": float(tnr),
            "bal_acc": float((tpr + tnr) / 2) if n_f and n_s else np.nan,
            "det_time": float(norm.mean()) if len(norm) else np.nan,
            "lead_mean": float((tau[det] - ft[det]).mean()) if det.any() else np.nan,
            "early": float((det & (ft < tau - window)).sum() / n_f) if n_f else np.nan}


def _episodes(frame: pd.DataFrame) -> pd.DataFrame:
    """One row per episode of ``frame``: episode_id, task_id, shift, success, tau (NaN for a
    success or a censored failure), length (its scored steps: the last t + 1), sorted by id."""
    e = frame.drop_duplicates("episode_id").copy()
    e["episode_id"] = e["episode_id"].astype(str)
    length = frame.groupby(frame["episode_id"].astype(str))["t"].max() + 1
    e = e.sort_values("episode_id").reset_index(drop=True)
    e["length"] = e["episode_id"].map(length).to_numpy(float)
    succ = e["success"].astype(bool).to_numpy()
    e["tau"] = np.where(succ, np.nan, pd.to_numeric(e["tau"], errors="coerce").to_numpy(float))
    return e[["episode_id", "task_id", "shift", "success", "tau", "length"]]


def p95_first_onsets(S: np.ndarray, threshold: float, consecutive: int = 2, active_steps: int = 3,
                     cooldown: int = 5) -> tuple[np.ndarray, list, list]:
    """The percentile controller replayed on each row of ``S`` (n, T) (NaN padding past an
    episode's end is cut off) → (first onset step (n,), −1 if none; [active (len,)], [onset (len,)])."""
    first, acts, ons = np.full(len(S), -1), [], []
    for i, row in enumerate(S):
        fin = np.flatnonzero(np.isfinite(row))
        row = row[: fin[-1] + 1] if len(fin) else row[:0]
        a, o = replay(row, threshold, consecutive, active_steps, cooldown)
        acts.append(a)
        ons.append(o)
        if o.any():
            first[i] = int(np.argmax(o))
    return first, acts, ons


def _fold_bands(fs: pd.DataFrame, col: str, alphas, fit_fraction, seed, smooth, min_episodes, sigma_floor):
    cal = fs[(fs["partition"] == "calibrate") & (fs["shift"] == "clean")]
    succ = cal[cal["success"].astype(bool)]
    _, S = episode_matrix(succ, col)
    return cal, fit_band(S, alphas, fit_fraction, seed, smooth, min_episodes, sigma_floor)


def check_disjoint(fs: pd.DataFrame, fold: str) -> None:
    """Raise ValueError if a calibration episode of fold ``fold`` is also an evaluation episode."""
    cal = set(fs.loc[fs["partition"] == "calibrate", "episode_id"].astype(str))
    ev = set(fs.loc[fs["partition"] == "evaluate", "episode_id"].astype(str))
    if cal & ev:
        raise ValueError(f"conformal: fold {fold}: calibration and evaluation share episode {sorted(cal & ev)[0]!r} "
                         "(use a protocol with disjoint collections, e.g. heldout)")


def conformal_table(scores: pd.DataFrame, columns: Iterable[tuple[str, int, str]], K: int,
                    alphas: Sequence[float] = (0.05, 0.1, 0.2), percentile: float = 95,
                    consecutive: int = 2, active_steps: int = 3, cooldown: int = 5,
                    window_factor: float = 3, fit_fraction: float = 0.5, seed: int = 0,
                    smooth: int = 9, min_episodes: int = 5, sigma_floor: float = 0.25) -> pd.DataFrame:
    """The conformal band and the percentile controller side by side, on every evaluate shift.

    For each fold and monitor column: the band (:func:`fit_band`) from the fold's successful
    clean calibrate episodes and θ (:func:`earlywarn.analysis.warnings.calibrate_threshold`) from
    all its clean calibrate steps, as the ``warnings`` stage does. Calibration and evaluation
    episodes must be disjoint (:func:`check_disjoint`).

    Returns
    -------
    One row per (fold, monitor, layer, shift, method, alpha): method ``conformal`` (alpha = α,
    ``c`` = c_α) or ``percentile`` (alpha NaN, ``threshold`` = θ), with n_fit / n_cal (the
    band's split), n_calibration (successful calibration episodes) and :func:`outcomes`' fields.
    """
    window = float(window_factor) * int(K)
    alphas = [float(a) for a in alphas]
    rows = []
    for fold in dict.fromkeys(scores["fold"]):
        fs = scores[scores["fold"] == fold]
        check_disjoint(fs, fold)
        ev = fs[fs["partition"] == "evaluate"]
        for kind, layer, col in columns:
            cal, band = _fold_bands(fs, col, alphas, fit_fraction, seed, smooth, min_episodes, sigma_floor)
            theta = calibrate_threshold(cal[col].to_numpy(), percentile)
            n_calib = int(cal.loc[cal["success"].astype(bool), "episode_id"].nunique())
            for shift in sorted(set(ev["shift"])):
                sub = ev[ev["shift"] == shift]
                eps = _episodes(sub)
                _, S = episode_matrix(sub, col, eps["episode_id"])
                base = {"fold": fold, "monitor": kind, "layer": layer, "shift": shift, "window": window,
                        "n_calibration": n_calib, "n_fit": band.n_fit, "n_cal": band.n_cal,
                        "n_episodes": len(eps)}
                succ, tau = eps["success"].to_numpy(bool), eps["tau"].to_numpy(float)
                length = eps["length"].to_numpy(float)
                if np.isfinite(theta) and np.isfinite(S).any():
                    first = p95_first_onsets(S, theta, consecutive, active_steps, cooldown)[0]
                    out = outcomes(first, succ, tau, window, length)
                else:
                    out = {k: np.nan for k in outcomes([], [], [], window)} | {"n_failed": 0, "n_success": 0}
                rows.append({**base, "method": "percentile", "alpha": np.nan, "percentile": float(percentile),
                             "threshold": theta, "c": np.nan, **out})
                for a in alphas:
                    if band.defined and np.isfinite(S).any():
                        out = outcomes(band.first_flag(S, a), succ, tau, window, length)
                    else:
                        out = {k: np.nan for k in outcomes([], [], [], window)} | {"n_failed": 0, "n_success": 0}
                    rows.append({**base, "method": "conformal", "alpha": a, "percentile": np.nan,
                                 "threshold": np.nan, "c": band.c.get(a, np.nan), **out})
    return pd.DataFrame(rows)


def pick_examples(episodes: pd.DataFrame, n: int) -> list[str]:
    """Up to ``n`` failed (with a failure time) and ``n`` successful episode ids of
    ``episodes`` (:func:`_episodes` rows), evenly spaced in episode-id order (deterministic)."""
    out = []
    for mask in (~episodes["success"].astype(bool) & np.isfinite(episodes["tau"]), episodes["success"].astype(bool)):
        ids = sorted(episodes.loc[mask, "episode_id"])
        if ids and n > 0:
            pick = np.unique(np.round(np.linspace(0, len(ids) - 1, min(n, len(ids)))).astype(int))
            out += [ids[i] for i in pick]
    return out


def example_traces(scores: pd.DataFrame, columns: Iterable[tuple[str, int, str]], shift: str, n: int,
                   alphas: Sequence[float] = (0.05, 0.1, 0.2), percentile: float = 95,
                   consecutive: int = 2, active_steps: int = 3, cooldown: int = 5,
                   fit_fraction: float = 0.5, seed: int = 0, smooth: int = 9,
                   min_episodes: int = 5, sigma_floor: float = 0.25) -> pd.DataFrame:
    """Per-step scores of a few evaluate episodes of ``shift`` (:func:`pick_examples`, per
    fold) with the percentile threshold, its replayed warning state and onsets, and the band
    and first flag at every α: one row per (fold, episode, t, monitor column, α), columns
    :data:`TRACE_COLUMNS` (the paper's score-trace figure reads it)."""
    alphas = [float(a) for a in alphas]
    frames = []
    for fold in dict.fromkeys(scores["fold"]):
        fs = scores[scores["fold"] == fold]
        ev = fs[(fs["partition"] == "evaluate") & (fs["shift"] == shift)]
        eps = _episodes(ev)
        ids = pick_examples(eps, n)
        if not ids:
            continue
        eps = eps.set_index("episode_id").loc[ids].reset_index()
        sub = ev[ev["episode_id"].astype(str).isin(ids)]
        for kind, layer, col in columns:
            cal, band = _fold_bands(fs, col, alphas, fit_fraction, seed, smooth, min_episodes, sigma_floor)
            theta = calibrate_threshold(cal[col].to_numpy(), percentile)
            _, S = episode_matrix(sub, col, ids)
            if np.isfinite(theta):
                _, acts, ons = p95_first_onsets(S, theta, consecutive, active_steps, cooldown)
            else:
                acts = ons = [np.zeros(0, bool)] * len(ids)
            for i, e in eps.iterrows():
                ts = np.sort(sub.loc[sub["episode_id"].astype(str) == e["episode_id"], "t"].to_numpy(np.int64))
                act, on = (np.r_[x, np.zeros(S.shape[1] - len(x), bool)][ts] for x in (acts[i], ons[i]))
                for a in alphas:
                    b = band.threshold(a, S.shape[1])[ts] if S.shape[1] else np.zeros(0)
                    f = band.first_flag(S[i:i + 1], a)[0]
                    frames.append(pd.DataFrame({
                        "fold": fold, "episode_id": e["episode_id"], "task_id": int(e["task_id"]), "shift": shift,
                        "success": bool(e["success"]), "tau": float(e["tau"]), "t": ts, "monitor": kind,
                        "layer": int(layer), "score": S[i, ts], "p95": theta, "p95_active": act, "p95_onset": on,
                        "alpha": a, "band": b, "flag": ts == f}))
    if not frames:
        return pd.DataFrame({c: [] for c in TRACE_COLUMNS})
    return pd.concat(frames, ignore_index=True)[TRACE_COLUMNS]
