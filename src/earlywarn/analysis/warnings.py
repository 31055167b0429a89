"""Warnings: the controller (a small state machine) and its offline replay.

One name for one concept: the ``warnings`` stage replays :class:`WarningController` on the
score table; :mod:`earlywarn.analysis.online` runs the same controller live during a rollout
(config ``warnings.online``) and summarises such rollouts.

Controller, per episode, with threshold θ:

* **idle** — a step *crosses* when its score is > θ (strictly; NaN never crosses). After
  ``consecutive`` crossings in a row, a warning **onset** happens at that step;
* **active** — the onset step and the next ``active_steps − 1`` steps are under warning;
  crossings are not counted;
* **cooldown** — the following ``cooldown`` steps are not under warning and crossings are not
  counted; then back to idle with the crossing count at 0.

θ is the ``percentile``-th percentile (numpy's linear interpolation) of the scores of every
kept step of the clean calibration episodes.

Per-episode outcome (failed episode with failure step τ, window W = window_factor·K):

* lead time = τ − t₁, where t₁ is the first onset inside [τ − W, τ]; none if no onset there;
* onsets before τ − W are **false alarms**, reported apart (never counted as lead — flaw 6);
* in a successful episode every onset is a false alarm. Steps after τ are not replayed
  (post-failure steps are excluded everywhere).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np
import pandas as pd


class WarningController:
    """Online controller. ``step(score)`` → ``(active, onset)`` for the current step."""

    def __init__(self, threshold: float, consecutive: int = 2, active_steps: int = 3, cooldown: int = 5):
        if consecutive < 1 or active_steps < 1 or cooldown < 0:
            raise ValueError("alarms: consecutive, active_steps >= 1 and cooldown >= 0 required")
        self.threshold = float(threshold)
        self.consecutive, self.active_steps, self.cooldown = int(consecutive), int(active_steps), int(cooldown)
        self.reset()

    def reset(self) -> None:
        self.state = "idle"
        self.count = 0          # consecutive crossings so far (idle only)
        self.left = 0           # steps left in the current active / cooldown phase

    def step(self, score: float) -> tuple[bool, bool]:
        if self.state == "active":
            self.left -= 1
            active = True
            if self.left == 0:
                self._enter_cooldown()
            return active, False
        if self.state == "cooldown":
            self.left -= 1
            if self.left == 0:
                self.state = "idle"
            return False, False
        crossed = bool(np.isfinite(score) and score > self.threshold)
        self.count = self.count + 1 if crossed else 0
        if self.count >= self.consecutive:
            self.count = 0
            if self.active_steps > 1:
                self.state, self.left = "active", self.active_steps - 1
            else:
                self._enter_cooldown()
            return True, True
        return False, False

    def _enter_cooldown(self) -> None:
        if self.cooldown > 0:
            self.state, self.left = "cooldown", self.cooldown
        else:
            self.state, self.left = "idle", 0


def calibrate_threshold(clean_scores: np.ndarray, percentile: float = 95) -> float:
    """θ = ``percentile``-th percentile of finite clean calibration scores (NaN if none)."""
    s = np.asarray(clean_scores, dtype=float)
    s = s[np.isfinite(s)]
    return float(np.percentile(s, percentile)) if len(s) else float("nan")


def replay(scores: np.ndarray, threshold: float, consecutive: int = 2, active_steps: int = 3,
           cooldown: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Replay one episode's scores (n,) in time order → (active (n,) bool, onset (n,) bool)."""
    c = WarningController(threshold, consecutive, active_steps, cooldown)
    active = np.zeros(len(scores), bool)
    onset = np.zeros(len(scores), bool)
    if not np.isfinite(threshold):
        return active, onset
    for i, s in enumerate(scores):
        active[i], onset[i] = c.step(s)
    return active, onset


def episode_outcome(t: np.ndarray, onset: np.ndarray, active: np.ndarray, tau: float,
                    window: float) -> dict:
    """Outcome of one replayed episode (``tau`` NaN for a success). ``t`` (n,) sorted."""
    t = np.asarray(t)
    on_t = t[np.asarray(onset, bool)]
    out = {"n_steps": int(len(t)), "n_active": int(np.sum(active)), "n_onsets": int(len(on_t)),
           "lead": np.nan, "n_false": int(len(on_t))}
    if np.isfinite(tau):
        inside = on_t[(on_t >= tau - window) & (on_t <= tau)]
        out["n_false"] = int(np.sum(on_t < tau - window))
        if len(inside):
            out["lead"] = float(tau - inside.min())
    return out


def replay_frame(frame: pd.DataFrame, score: str, threshold: float, window: float,
                 consecutive: int = 2, active_steps: int = 3, cooldown: int = 5,
                 active_col: str | None = None) -> pd.DataFrame:
    """Per-episode outcomes. ``frame`` holds kept steps with episode_id, t, tau, success and
    the ``score`` column. If ``active_col`` is given (online runs: the recorded
    ``warning_active``), onsets are its rising edges instead of a replay."""
    rows = []
    for eid, g in frame.sort_values(["episode_id", "t"]).groupby("episode_id", sort=True):
        if active_col is None:
            active, onset = replay(g[score].to_numpy(float), threshold, consecutive, active_steps, cooldown)
        else:
            active = g[active_col].fillna(False).to_numpy(bool)
            onset = active & ~np.r_[False, active[:-1]]
        success = bool(g["success"].iloc[0])
        tau = float(g["tau"].iloc[0]) if not success else np.nan
        rows.append({"episode_id": eid, "success": success,
                     "censored": (not success) and not np.isfinite(tau),   # aborted before any event: no tau
                     **episode_outcome(g["t"].to_numpy(), onset, active, tau, window)})
    return pd.DataFrame(rows)


def summarize(outcomes: pd.DataFrame) -> dict:
    """Onsets/episode, % steps active, lead time (mean/median over failed episodes detected in
    the window), detection rate (over failed episodes with a failure time: censored episodes,
    aborted before any event, are neither failures nor successes), false alarms/episode (all
    episodes)."""
    n = len(outcomes)
    if n == 0:
        return {"n_episodes": 0, "n_failed": 0, "n_censored": 0, "onsets_per_ep": np.nan, "pct_active": np.nan,
                "lead_mean": np.nan, "lead_median": np.nan, "detected": np.nan, "false_per_ep": np.nan}
    censored = outcomes["censored"].astype(bool) if "censored" in outcomes else pd.Series(False, outcomes.index)
    failed = outcomes[~outcomes["success"].astype(bool) & ~censored]
    leads = failed["lead"].dropna()
    return {
        "n_episodes": int(n), "n_failed": int(len(failed)), "n_censored": int(censored.sum()),
        "onsets_per_ep": float(outcomes["n_onsets"].mean()),
        "pct_active": float(100.0 * outcomes["n_active"].sum() / max(outcomes["n_steps"].sum(), 1)),
        "lead_mean": float(leads.mean()) if len(leads) else np.nan,
        "lead_median": float(leads.median()) if len(leads) else np.nan,
        "detected": float(len(leads) / len(failed)) if len(failed) else np.nan,
        "false_per_ep": float(outcomes["n_false"].mean()),
    }


def warning_table(scores: pd.DataFrame, columns: Iterable[tuple[str, int, str]], K: int,
                  percentile: float = 95, consecutive: int = 2, active_steps: int = 3,
                  cooldown: int = 5, window_factor: float = 3) -> pd.DataFrame:
    """Offline (passive) replay for every monitor column of a score table.

    For each fold and monitor: θ from the fold's clean calibrate steps, then replay on the
    calibrate partition (``shift = clean``) and on each shift of the evaluate partition.
    One row per (fold, monitor, layer, partition, shift) with :func:`summarize`'s fields.
    """
    window = float(window_factor) * int(K)
    rows = []
    for fold in dict.fromkeys(scores["fold"]):
        fs = scores[scores["fold"] == fold]
        cal = fs[(fs["partition"] == "calibrate") & (fs["shift"] == "clean")]
        for kind, layer, col in columns:
            theta = calibrate_threshold(cal[col].to_numpy(), percentile)
            for part in ("calibrate", "evaluate"):
                p = fs[fs["partition"] == part]
                for shift in sorted(set(p["shift"])):
                    sub = p[p["shift"] == shift]
                    if np.isfinite(theta):
                        out = replay_frame(sub, col, theta, window, consecutive, active_steps, cooldown)
                        summ = summarize(out)
                    else:
                        summ = summarize(pd.DataFrame())
                        summ["n_episodes"] = int(sub["episode_id"].nunique())
                    rows.append({"fold": fold, "monitor": kind, "layer": layer, "partition": part,
                                 "shift": shift, "threshold": theta, "window": window, **summ})
    return pd.DataFrame(rows)
