"""Protocols: which episodes fit the monitors, calibrate the warning threshold, and evaluate.

* ``matched_reset`` (the study's): fit, calibrate and evaluate on the same collection, so the
  same tasks, resets and seed (a re-creation of the original evaluation, not a held-out one).
* ``heldout``: fit on one collection, calibrate on clean episodes of a second, evaluate on a
  third; no episode, reset or seed may be shared (checked by :func:`check_disjoint`).
* ``task_holdout``: like ``heldout``, in leave-one-task-out folds: fold ``task{j}`` fits and
  calibrates on the other tasks and evaluates on task ``j`` only.

Partitions of one fold:

* ``fit`` — the fitting collection's episodes of shift ``fit.shift`` (failed and successful),
  plus its *clean successful* episodes when ``fit.clean_successes`` is true (default false, as
  the study);
* ``calibrate`` — clean episodes of the calibration collection;
* ``evaluate`` — every episode (all shifts) of the evaluation collection.

* ``seen`` and ``unseen`` (the field's protocols, ActProbe/SAFE; one collection, typically an
  imported one): one fold ``seed{s}`` per seed of ``protocols.<p>.seeds``. ``seen``: within each
  task and outcome (success, failure) the episodes are shuffled (numpy's generator seeded with
  ``[s, 0]``) and the first ⌊0.7 n⌋ fit, the next ⌊0.15 n⌋ calibrate, the rest evaluate.
  ``unseen``: ``heldout_tasks`` tasks drawn at random (generator ``[s, 1]``) are evaluated whole
  (``heldout_tasks`` of the fold lists them); the other tasks' episodes, per outcome, ⌊0.7 n⌋ fit
  and the rest calibrate. Folds are replicates: ``aggregate = "mean"`` tells the metrics and
  bootstrap stages to average each number over them (the other protocols pool their folds).
  Each fold has its own ``tmin`` (from its fit partition); a task without a successful fit
  episode (an unseen task) reads the median of the fit tasks' T_min: their shortest would let a
  single one-step success set every unseen task's time scale.

The split also records ``tmin``: per task, the length of its shortest successful episode in
the fitting collection (any shift), the time scale of the time-matched metrics
(:mod:`earlywarn.analysis.evaluate`); a task without a successful episode there gets
``tmin_fallback``, the shortest over every task (or the longest episode when nothing succeeded).
"""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from earlywarn.config import DISJOINT_PROTOCOLS as DISJOINT   # one list, checked at parse time too
from earlywarn.config import FIELD_PROTOCOLS

PARTITIONS = ("fit", "calibrate", "evaluate")


class SplitError(ValueError):
    """Partitions of a protocol that must be disjoint share an episode, reset or seed."""


def make_split(protocol: str, spec: Mapping[str, str], episodes: Mapping[str, pd.DataFrame],
               fit_shift: str, clean_successes: bool = False) -> dict:
    """Build the split of one protocol.

    Parameters
    ----------
    protocol : ``matched_reset`` | ``heldout`` | ``task_holdout``.
    spec : ``{"fit": collection, "calibrate": collection, "evaluate": collection}``.
    episodes : {collection: episodes table (episode_id, shift, task_id, seed, reset_id, success,
        n_steps)}.
    fit_shift : the shift the monitors are fitted on.
    clean_successes : add the fitting collection's clean successful episodes to ``fit``.

    Returns
    -------
    ``{"protocol", "spec", "folds": [{"name", "heldout_task", "fit", "calibrate", "evaluate"}],
    "tmin", "tmin_fallback"}`` with sorted episode-id lists.
    """
    fe = episodes[spec["fit"]]
    fit_mask = fe["shift"] == fit_shift
    if clean_successes:
        fit_mask |= (fe["shift"] == "clean") & fe["success"].astype(bool)
    fit = fe[fit_mask]
    ce = episodes[spec["calibrate"]]
    cal = ce[ce["shift"] == "clean"]
    ev = episodes[spec["evaluate"]]

    def ids(df):
        return sorted(df["episode_id"].astype(str))

    folds = []
    if protocol == "task_holdout":
        tasks = sorted(set(ev["task_id"].astype(int)))
        for task in tasks:
            folds.append({
                "name": f"task{task}", "heldout_task": int(task),
                "fit": ids(fit[fit["task_id"] != task]),
                "calibrate": ids(cal[cal["task_id"] != task]),
                "evaluate": ids(ev[ev["task_id"] == task]),
            })
    else:
        folds.append({"name": "all", "heldout_task": None, "fit": ids(fit),
                      "calibrate": ids(cal), "evaluate": ids(ev)})
    tmin, fallback = shortest_successes(fe)
    return {"protocol": protocol, "spec": dict(spec), "fit_shift": fit_shift,
            "clean_successes": bool(clean_successes), "aggregate": "pool", "folds": folds, "tmin": tmin,
            "tmin_fallback": fallback}


#: the field's partition shares: seen (fit, calibrate; the rest evaluates), unseen (fit; the rest calibrates)
SEEN_SHARES = (0.70, 0.15)
UNSEEN_FIT_SHARE = 0.70


def field_split(protocol: str, spec: Mapping[str, str], episodes: pd.DataFrame, fit_shift: str,
                seeds: Sequence[int] = (0, 1, 2), heldout_tasks: int = 3) -> dict:
    """The ``seen`` / ``unseen`` split of one collection's ``fit_shift`` episodes (module
    docstring): one fold per seed, each with its own ``tmin`` (its fit partition's shortest
    successful episode per task) and, for ``unseen``, ``heldout_tasks``."""
    eps = episodes[episodes["shift"] == fit_shift].drop_duplicates("episode_id")
    tasks = sorted(int(t) for t in set(eps["task_id"]))
    if protocol == "unseen" and not 0 < int(heldout_tasks) < len(tasks):
        raise SplitError(f"split: unseen holds out {heldout_tasks} of the {len(tasks)} tasks of {spec['evaluate']!r} "
                         f"(must leave at least one task to fit on)")
    folds = []
    for seed in seeds:
        rng = np.random.default_rng([int(seed), 0 if protocol == "seen" else 1])
        held = sorted(int(t) for t in rng.choice(tasks, int(heldout_tasks), replace=False)) if protocol == "unseen" else []
        part = {p: [] for p in PARTITIONS}
        for task in tasks:
            g = eps[eps["task_id"].astype(int) == task]
            if task in held:
                part["evaluate"] += list(g["episode_id"].astype(str))
                continue
            for outcome in (True, False):
                grp = sorted(g.loc[g["success"].astype(bool) == outcome, "episode_id"].astype(str))
                grp = [grp[i] for i in rng.permutation(len(grp))]
                n = len(grp)
                n_fit = math.floor(n * (SEEN_SHARES[0] if protocol == "seen" else UNSEEN_FIT_SHARE))
                n_cal = math.floor(n * SEEN_SHARES[1]) if protocol == "seen" else n - n_fit
                part["fit"] += grp[:n_fit]
                part["calibrate"] += grp[n_fit:n_fit + n_cal]
                part["evaluate"] += grp[n_fit + n_cal:]
        tmin, fallback = shortest_successes(eps[eps["episode_id"].astype(str).isin(set(part["fit"]))])
        if tmin:        # an unseen task reads the fit tasks' median T_min, not their shortest one
            fallback = int(round(float(np.median(list(tmin.values())))))
        folds.append({"name": f"seed{int(seed)}", "heldout_task": None, "heldout_tasks": held,
                      **{p: sorted(v) for p, v in part.items()}, "tmin": tmin, "tmin_fallback": fallback})
    tmin, fallback = shortest_successes(eps)
    return {"protocol": protocol, "spec": dict(spec), "fit_shift": fit_shift, "clean_successes": False,
            "aggregate": "mean", "seeds": [int(s) for s in seeds], "heldout_tasks": int(heldout_tasks),
            "folds": folds, "tmin": tmin, "tmin_fallback": fallback}


def check_partitions(split: Mapping) -> None:
    """Raise :class:`SplitError` if two partitions of a fold share an episode id."""
    for fold in split["folds"]:
        for a, b in itertools.combinations(PARTITIONS, 2):
            shared = set(fold[a]) & set(fold[b])
            if shared:
                raise SplitError(f"split: {split['protocol']} fold {fold['name']}: partitions {a} and {b} share "
                                 f"episode {sorted(shared)[0]!r}")


def shortest_successes(episodes: pd.DataFrame) -> tuple[dict, int]:
    """({task (str): shortest successful episode's n_steps}, fallback) of an episodes table."""
    if "n_steps" not in episodes.columns or not len(episodes):
        return {}, 0
    ok = episodes[episodes["success"].astype(bool)]
    tmin = {str(int(t)): int(g["n_steps"].min()) for t, g in ok.groupby("task_id")}
    fallback = min(tmin.values()) if tmin else int(episodes["n_steps"].max())
    return tmin, int(fallback)


def check_disjoint(split: Mapping, episodes: pd.DataFrame) -> None:
    """Raise :class:`SplitError` if two partitions of a fold share an episode id, a seed or a
    reset id (``episodes`` must cover every id in the split)."""
    ep = episodes.drop_duplicates("episode_id").set_index("episode_id")
    for fold in split["folds"]:
        parts = {p: ep.loc[fold[p]] for p in PARTITIONS}
        for a, b in itertools.combinations(PARTITIONS, 2):
            for what, col in (("episode", None), ("seed", "seed"), ("reset", "reset_id")):
                va = set(parts[a].index) if col is None else set(parts[a][col].astype(int))
                vb = set(parts[b].index) if col is None else set(parts[b][col].astype(int))
                shared = va & vb
                if shared:
                    raise SplitError(
                        f"split: {split['protocol']} fold {fold['name']}: partitions {a} and {b} "
                        f"share {what} {sorted(shared)[0]!r}")
        if fold["heldout_task"] is not None:
            t = fold["heldout_task"]
            if (parts["fit"]["task_id"] == t).any() or (parts["calibrate"]["task_id"] == t).any():
                raise SplitError(f"split: task_holdout fold {fold['name']} fits or calibrates on task {t}")


def make_protocol_split(protocol: str, cfg: Mapping, episodes: pd.DataFrame, collections) -> dict:
    """The split stage's call: :func:`make_split` from the config (``protocols.<protocol>``,
    ``fit.shift``, ``fit.clean_successes``) and an episodes table with a ``collection`` column,
    checked disjoint (:func:`check_disjoint`) for the protocols that must be."""
    by = {c: episodes[episodes["collection"] == c] for c in collections}
    spec = cfg["protocols"][protocol]
    if protocol in FIELD_PROTOCOLS:
        sp = field_split(protocol, {r: spec[r] for r in PARTITIONS}, by[spec["fit"]], cfg["fit"]["shift"],
                         spec.get("seeds", (0, 1, 2)), spec.get("heldout_tasks", 3))
        check_partitions(sp)
        return sp
    sp = make_split(protocol, spec, by, cfg["fit"]["shift"], cfg["fit"]["clean_successes"])
    if protocol in DISJOINT:
        check_disjoint(sp, episodes)
    return sp


def save_split(path: str | Path, split: Mapping) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(split, fh, indent=1, sort_keys=True)
        fh.write("\n")


def load_split(path: str | Path) -> dict:
    with open(path) as fh:
        return json.load(fh)
