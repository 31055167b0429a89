"""Step labels around the failure time τ (one horizon K for fitting and evaluation).

τ comes from the label stage's detectors (:mod:`earlywarn.analysis.detectors`): the failure
event's onset (``labels.tau: onset``, the default) or the step it was confirmed (``confirm``,
the reference study's timing). For a failed episode with failure step τ and a step t, let
``d = τ − t``; with ``onset`` the failure has begun at τ itself, so τ is the first post-failure
step and the positives are the K steps before it:

==========  ==============================================  ======  ============  ==============
role        condition (onset; confirm)                      y       evaluation    fitting
==========  ==============================================  ======  ============  ==============
``pos``     1 ≤ d ≤ K;  0 ≤ d ≤ K                           1       yes           positive
``band``    K < d ≤ band_factor·K                           0       yes           omitted
``neg``     d > band_factor·K                               0       yes           negative
``post``    d ≤ 0;  d < 0 (after τ)                         --      excluded      excluded
==========  ==============================================  ======  ============  ==============

Every step of a successful episode is ``neg`` (y = 0). A source that gives no failure times
(an imported collection of outcomes only, ``outcome_only``) labels every step of a failed
episode ``fail`` (y = 1, kept: fitted as a positive, as the field's probes are trained, and
scored); its step-level τ metrics do not exist (the tables say "no failure time"). Post-failure steps (t > τ) are
*excluded from fitting and evaluation alike* (``labels.post_failure: exclude``), and from the
warning replay: the original code dropped them when fitting but scored them as negatives when
evaluating (flaw 7). Negatives of the fitting subset are capped at ``negative_cap`` × positives
by a seeded draw without replacement (:func:`fit_subset`).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np
import pandas as pd

#: columns of the label table (one row per step)
LABEL_COLUMNS = ["episode_id", "shard", "row", "t", "shift", "task_id", "seed", "reset_id",
                 "success", "tau", "y", "role", "keep"]


def label_steps(episodes: pd.DataFrame, steps: pd.DataFrame, k: int, band_factor: float = 3,
                post_failure: str = "exclude", tau: str = "onset", outcome_only: bool = False) -> pd.DataFrame:
    """The label table: one row per step, columns :data:`LABEL_COLUMNS`.

    Parameters
    ----------
    episodes : episodes table with ``failure_t`` (τ; NaN/null for successes:
        :func:`earlywarn.analysis.detectors.failure_times`).
    steps : steps table with ``episode_id``, ``t``, ``row`` (and ``shard`` if several shards).
    k : horizon K ≥ 1 (onset: y = 1 iff 1 ≤ τ − t ≤ K; confirm: 0 ≤ τ − t ≤ K).
    band_factor : fitting negatives lie more than ``band_factor·K`` steps before τ.
    post_failure : only ``"exclude"`` (steps from τ on (onset), after τ (confirm) leave fitting
        and evaluation).
    tau : ``onset`` | ``confirm`` (``labels.tau``: what τ marks).
    outcome_only : the failed episodes have no τ (an outcome-only source): their steps are
        ``fail`` (y = 1, kept).

    Returns
    -------
    DataFrame with ``y`` (int8; 0 for post-failure rows, which have ``keep = False``).
    """
    if int(k) < 1:
        raise ValueError(f"labels: horizon_k = {k} is not allowed (must be >= 1)")
    if post_failure != "exclude":
        raise ValueError(f"labels: post_failure = {post_failure!r} is not allowed (allowed values: exclude)")
    if tau not in ("onset", "confirm"):
        raise ValueError(f"labels: tau = {tau!r} is not allowed (allowed values: onset, confirm)")
    first = 1 if tau == "onset" else 0          # the nearest positive step before τ
    ep = episodes.set_index("episode_id")
    missing = set(steps["episode_id"].unique()) - set(ep.index)
    if missing:
        raise ValueError(f"labels: steps of unknown episode {sorted(missing)[0]!r}")
    st = steps[["episode_id", "t", "row"] + (["shard"] if "shard" in steps.columns else [])].copy()
    if "shard" not in st.columns:
        st["shard"] = 0
    info = ep.loc[st["episode_id"], ["shift", "task_id", "seed", "reset_id", "success", "failure_t"]]
    for c in ["shift", "task_id", "seed", "reset_id", "success"]:
        st[c] = info[c].to_numpy()
    success = st["success"].to_numpy(bool)
    tau = pd.to_numeric(info["failure_t"], errors="coerce").to_numpy(float)
    tau[success] = np.nan
    # an episode ended by the online ``abort`` response before any detector fired has no τ
    # (the monitor's own trigger is never used as τ, flaw 5): it is censored — no labels, kept
    # out of fitting and AUROC/AUPRC; the online warning summaries still count its onsets.
    aborted = (ep.loc[st["episode_id"], "aborted"].fillna(False).to_numpy(bool)
               if "aborted" in ep.columns else np.zeros(len(st), bool))
    censored = ~success & ~np.isfinite(tau) & aborted
    outcome = ~success & ~np.isfinite(tau) & ~aborted & bool(outcome_only)
    bad = ~success & ~np.isfinite(tau) & ~aborted & ~outcome
    if bad.any():
        raise ValueError(f"labels: failed episode {st['episode_id'].iloc[np.argmax(bad)]!r} has no failure_t")
    st["tau"] = tau
    t = st["t"].to_numpy(float)
    d = tau - t
    role = np.full(len(st), "neg", dtype=object)
    fail = ~success
    role[fail & (d <= band_factor * k)] = "band"
    role[fail & (d >= first) & (d <= k)] = "pos"
    role[fail & (d < first)] = "post"
    role[censored] = "censored"
    role[outcome] = "fail"
    st["role"] = role
    st["y"] = ((role == "pos") | (role == "fail")).astype(np.int8)
    st["keep"] = (role != "post") & (role != "censored")
    return st[LABEL_COLUMNS].reset_index(drop=True)


def fit_subset(labels: pd.DataFrame, episode_ids: Iterable[str] | None = None,
               negative_cap: float = 3.0, seed: int = 0) -> pd.DataFrame:
    """Rows used to fit the logistic probe: positives (``pos``; ``fail`` of an outcome-only
    source) plus (capped) negatives, band omitted.

    Negatives are ``neg`` steps of failed episodes (more than band_factor·K before τ) and all
    steps of successful episodes. If there are more than ``floor(negative_cap · n_pos)`` of
    them, that many are drawn without replacement with ``numpy.random.default_rng(seed)``.
    Returns the selected label rows (sorted by shard, row) with their ``y``.
    """
    lab = labels if episode_ids is None else labels[labels["episode_id"].isin(set(episode_ids))]
    pos = lab[lab["role"].isin(("pos", "fail"))]
    neg = lab[lab["role"] == "neg"]
    cap = int(np.floor(negative_cap * len(pos)))
    if len(neg) > cap:
        rng = np.random.default_rng(seed)
        pick = np.sort(rng.choice(len(neg), size=cap, replace=False))
        neg = neg.iloc[pick]
    out = pd.concat([pos, neg]).sort_values(["shard", "row"], kind="stable")
    return out.reset_index(drop=True)


def eval_rows(labels: pd.DataFrame, with_successes: bool) -> pd.DataFrame:
    """Rows that enter AUROC/AUPRC: labelled (non-post-failure) steps of failed episodes (main),
    plus every step of successful episodes as negatives when ``with_successes``."""
    keep = labels["keep"].to_numpy(bool, copy=True)     # a copy: never write into ``labels``
    if not with_successes:
        keep &= ~labels["success"].to_numpy(bool)
    return labels[keep]
