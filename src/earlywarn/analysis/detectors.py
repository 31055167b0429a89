"""Failure events and τ from the trace's world state: the label stage's detectors.

The rollout records, per step, the world state after the step's action (``world.parquet``: the
end effector, the finger width, which movable objects the finger pads touch, every movable
object's body position, and one *goal term* per BDDL goal predicate: LIBERO's own check
``sat``, the continuous distance ``dist`` left to satisfy it and the hand's distance ``reach`` to
what must move; :mod:`earlywarn.collect.progress`). This module interprets it, so a threshold or
τ's definition changes the labels and never a rollout.

**Progress** is a ratchet over the goal terms (:func:`progress_steps`): a step *improves* the
episode's best-so-far progress when it satisfies more predicates than ever before (the terms'
bests then start again from that step), or when an unsatisfied term's ``dist`` or ``reach``
falls more than the tolerance below its best so far (``tol`` metres; ``tol_rad`` for a hinge's
``dist``) *and* more than the tolerance within the last ``window`` steps (below its value
``window`` steps before, or at the step its best started if that is later). Progress at the pace
of the study's stall rule (the tolerance per window) accumulates, the best moving in steps of the
tolerance; a drift slower than that does not: a hand frozen 5 cm from the pudding whose distance
creeps 1.5 cm in 180 steps is no progress (the audit found three such episodes, their onset
100-180 steps late, under the ratchet without the window).

**Events**, each with ``t_onset`` (the step the failure began) and ``t_confirm`` (the step a
detector watching the episode could know it), and ``recovered``:

- ``goal_drift`` (a stall): the episode's *last* improvement is followed by at least ``window``
  steps without one, to the end of the episode. ``t_onset`` = that last improvement (0 when
  nothing ever improved), ``t_confirm`` = ``t_onset + window``. Never recovered, by definition;
- ``pause``: ``window`` or more steps without improvement *followed* by one (a grasp, a
  re-approach): reported, never τ (``t_end`` = the improvement that ended it);
- ``drop``: a held object was released (``t_onset``, the release step), fell more than
  ``drop_fall`` below its height in the hand and lies more than ``drop_dist`` from the end
  effector, is not in its goal, and has come to rest (``t_confirm``: slower than
  ``settle_speed``, or ``settle_steps`` after the fall was seen). Recovered when the object is
  held again or its goal holds later. An object of the goal knocked or flung off the table (more
  than ``off_table_fall`` below its starting height, not in its goal: a gripper closing on an
  edge of the cream cheese can launch it metres away) is a drop too, held or not (another object
  leaving the table fails nothing: the audit's task-0 scene whose cream cheese slid off the
  table edge at step 3 by itself): ``t_onset`` = the start of the motion that took it there
  (back from the step it was seen low, while it moved faster than ``settle_speed``),
  ``t_confirm`` = at rest or ``settle_steps`` later;
- ``wrong_object``: the gripper holds (both pads on it, fingers closed below ``grasp_width``) a
  movable object the goal does not place: ``t_onset`` = the first step of the finger contact that
  led to the grasp, ``t_confirm`` = the grasp. Recovered when it is let go and progress improves
  afterwards;
- ``timeout``: a failed episode with no unrecovered event (it was still improving when the step
  limit came): ``t_confirm`` = its last step (only then is the failure known); ``t_onset`` = the
  onset of its longest pause, where the episode lost the time it lacked (a policy that hovers
  for 400 steps and re-approaches just before the limit failed when it began to hover; the
  audit's first timeouts were all such), or its last step when it never paused.

τ (:func:`detect_episode`): of a failed episode's unrecovered ``wrong_object`` and ``drop``
events, the one with the earliest onset is *the* failure (its kind is the episode's
``failure_kind``): once it happened the episode could not succeed, and the stall around it is
its consequence (a can lifted straight up and let go stalls before it falls); without one, the
final stall (``goal_drift``) is the failure; without that, the episode timed out. ``labels.tau: onset`` (default)
takes its ``t_onset`` as τ, ``confirm`` its ``t_confirm`` (the reference study's timing: the
step the detector fires). Successful episodes keep their events (pauses, recovered drops) and
get no τ; an episode the online ``abort`` response ended before any unrecovered event has none
either (censored: the monitor's own trigger never becomes τ, flaw 5).

Positions are real body positions (flaw 2); targets come from the goal predicates (flaw 1);
a carried object's progress is its distance to its destination, never the hand's to it (flaw 3).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Mapping

import numpy as np
import pandas as pd

from earlywarn.traces.shard import pos_columns, term_column

#: failure kinds an event can give (the rest time out)
EVENT_KINDS = ("wrong_object", "drop", "goal_drift")
TIMEOUT = "timeout"
FAILURE_KINDS = EVENT_KINDS + (TIMEOUT,)
#: a stall the episode recovered from
PAUSE = "pause"
#: every event kind, in report order
KINDS = ("goal_drift", PAUSE, "drop", "wrong_object", TIMEOUT)
#: which step of the failure event is τ (labels.tau)
TAU_MODES = ("onset", "confirm")
#: tie-break between events of the same onset
_PRIORITY = {"wrong_object": 0, "drop": 1, "goal_drift": 2}


@dataclass(frozen=True)
class DetectorParams:
    """The detectors' thresholds (config ``labels.detectors``; the study's where it had one).

    window : steps without improvement that make a stall (the study's goal_drift window, 25); an
        improvement is also more than the tolerance within this many steps.
    tol : improvement (m) a distance must make below its best, and within a window, to count
        (the study's 0.015).
    tol_rad : the same for the joint distance of a hinge (rad).
    grasp_width : fingers closed below this mean |joint| (m) hold what both pads touch.
    drop_fall, drop_dist : a released object has fallen this far (m) and lies this far from the
        hand (m) (the study's 0.06 and 0.12).
    drop_track_steps : steps after a release the object is watched for a fall.
    settle_speed, settle_steps : a fallen object is at rest below this speed (m/s), or this many
        steps after the fall was seen.
    off_table_fall : an object this far (m) below its starting height has left the table (a drop,
        held or not).
    control_dt : seconds per control step (LIBERO: 20 Hz).
    """

    window: int = 25
    tol: float = 0.015
    tol_rad: float = 0.05
    grasp_width: float = 0.036
    drop_fall: float = 0.06
    drop_dist: float = 0.12
    drop_track_steps: int = 40
    settle_speed: float = 0.02
    settle_steps: int = 15
    off_table_fall: float = 0.15
    control_dt: float = 0.05

    @classmethod
    def from_config(cls, cfg: Mapping | None) -> "DetectorParams":
        names = {f.name for f in fields(cls)}
        bad = sorted(set(cfg or {}) - names)
        if bad:
            raise ValueError(f"labels.detectors.{bad[0]} is not a detector parameter (allowed: {', '.join(sorted(names))})")
        return cls(**{k: v for k, v in (cfg or {}).items()})

    def to_dict(self) -> dict:
        return asdict(self)


def earliest_tau(kind: str, tau: str, params: DetectorParams) -> int | None:
    """The earliest step a failure of ``kind`` can have as τ under ``labels.tau = tau`` (None
    for a timeout's confirmation, always the last step): a stall's onset (a timeout's: its longest
    pause's) can be step 0 and its confirmation ``window``; a drop needs a release after a grasp
    (onset ≥ 1, confirmation ≥ 2); a wrong grasp can start at once."""
    if kind == TIMEOUT:
        return 0 if tau == "onset" else None
    if kind == "goal_drift":
        return 0 if tau == "onset" else int(params.window)
    if kind == "drop":
        return 1 if tau == "onset" else 2
    return 0


# ---------------------------------------------------------------------------------------------
# one episode's world rows as arrays
# ---------------------------------------------------------------------------------------------
class EpisodeWorld:
    """The world rows of one episode (in step order) as arrays, with its spec.

    Attributes: ``n``, ``eef`` (n, 3), ``finger`` (n,), ``grasp`` / ``touch`` (lists of sets),
    ``pos`` ({object: (n, 3)}), ``sat`` / ``dist`` / ``reach`` (n_terms, n)."""

    def __init__(self, world: pd.DataFrame, spec: Mapping):
        self.spec = spec
        self.objects = list(spec["objects"])
        self.targets = list(spec["targets"])
        self.terms = list(spec["terms"])
        self.n = len(world)
        self.eef = world[["eef_x", "eef_y", "eef_z"]].to_numpy(np.float64)
        self.finger = world["finger"].to_numpy(np.float64)
        self.grasp = [set(s.split(",")) if s else set() for s in world["grasp"].fillna("")]
        self.touch = [set(s.split(",")) if s else set() for s in world["touch"].fillna("")]
        self.pos = {o: world[pos_columns(o)].to_numpy(np.float64) for o in self.objects}
        k = len(self.terms)
        self.sat = np.zeros((k, self.n), bool)
        self.dist = np.zeros((k, self.n))
        self.reach = np.zeros((k, self.n))
        for j, term in enumerate(self.terms):
            self.sat[j] = world[term_column(term["i"], "sat")].to_numpy(bool)
            self.dist[j] = world[term_column(term["i"], "dist")].to_numpy(np.float64)
            self.reach[j] = world[term_column(term["i"], "reach")].to_numpy(np.float64)

    def held(self, obj: str, params: DetectorParams) -> np.ndarray:
        """(n,) bool: both pads on ``obj`` and the fingers closed below ``grasp_width``."""
        return np.array([obj in g for g in self.grasp]) & (self.finger < params.grasp_width)

    def placed(self, obj: str) -> np.ndarray:
        """(n,) bool: every goal term that places ``obj`` holds (False if none does)."""
        rows = [j for j, t in enumerate(self.terms) if t.get("object") == obj and t["kind"] in ("on", "in")]
        return self.sat[rows].all(axis=0) if rows else np.zeros(self.n, bool)


def progress_detail(ew: EpisodeWorld, params: DetectorParams) -> tuple[np.ndarray, np.ndarray]:
    """``(level_up, gains)``: (n,) bool, the steps that satisfied more predicates than ever
    before, and (n, n_terms, 2) bool, which unsatisfied term's ``dist`` (0) or ``reach`` (1)
    fell more than the tolerance below its best so far and within the last window at each step
    (module docstring); step 0 is the reference and never counts."""
    n, k = ew.n, len(ew.terms)
    level_up = np.zeros(n, bool)
    gains = np.zeros((n, k, 2), bool)
    if n == 0:
        return level_up, gains
    level = ew.sat.sum(axis=0)
    tol = np.array([[params.tol_rad if t.get("unit") == "rad" else params.tol, params.tol] for t in ew.terms]).reshape(k, 2)
    vals = np.stack([ew.dist, ew.reach], axis=1) if k else np.zeros((0, 2, n))     # (k, 2, n)
    best_level = level[0]
    best = np.where(ew.sat[:, None, 0], np.nan, vals[:, :, 0])
    start = np.zeros((k, 2), int)                             # the step each term's best started
    w = int(params.window)
    for t in range(1, n):
        if level[t] > best_level:
            level_up[t] = True
            best_level = level[t]
            best = np.where(ew.sat[:, None, t], np.nan, vals[:, :, t])
            start[:] = t
            continue
        v = vals[:, :, t]
        open_ = ~ew.sat[:, t]
        fresh = open_[:, None] & np.isnan(best)               # a term that came undone: its best starts now
        best = np.where(fresh, v, best)
        start = np.where(fresh, t, start)
        ref = np.take_along_axis(vals, np.maximum(start, t - w)[:, :, None], axis=2)[:, :, 0]
        gain = open_[:, None] & (v < best - tol) & (v < ref - tol)   # below the best, and moving now
        if gain.any():
            gains[t] = gain
            best = np.where(gain, v, best)
    return level_up, gains


def progress_steps(ew: EpisodeWorld, params: DetectorParams) -> np.ndarray:
    """(n,) bool: the steps at which the episode's best-so-far progress improved (a predicate
    more than ever satisfied, or a term's distance below its best by the tolerance)."""
    level_up, gains = progress_detail(ew, params)
    return level_up | gains.reshape(ew.n, -1).any(axis=1)


# ---------------------------------------------------------------------------------------------
# events
# ---------------------------------------------------------------------------------------------
def stall_events(improved: np.ndarray, params: DetectorParams) -> list[dict]:
    """Pauses (recovered stalls) and the final stall of an episode from its improvement steps."""
    n = len(improved)
    if n == 0:
        return []
    marks = [0] + [int(t) for t in np.flatnonzero(improved)]
    w = int(params.window)
    out = []
    for a, b in zip(marks, marks[1:]):
        if b - a > w:
            out.append({"kind": PAUSE, "t_onset": a, "t_confirm": a + w, "t_end": b, "recovered": True})
    last = marks[-1]
    if (n - 1) - last >= w:
        out.append({"kind": "goal_drift", "t_onset": last, "t_confirm": last + w, "recovered": False})
    return out


def drop_events(ew: EpisodeWorld, params: DetectorParams) -> list[dict]:
    """Drops of any held object (module docstring), each with its release (onset), the step its
    fall was first seen and its confirmation at rest."""
    out = []
    n = ew.n
    for obj in ew.objects:
        held = ew.held(obj, params)
        if not held.any():
            continue
        placed = ew.placed(obj)
        pos = ew.pos[obj]
        hold_z = released = falling = None
        for t in range(n):
            if held[t]:
                hold_z, released, falling = float(pos[t, 2]), None, None
                continue
            if t > 0 and held[t - 1] and hold_z is not None:
                released = (t, hold_z)
            if released is None:
                continue
            t0, z0 = released
            fall = z0 - float(pos[t, 2])
            sep = float(np.linalg.norm(pos[t] - ew.eef[t]))
            if falling is None and fall > params.drop_fall and sep > params.drop_dist and not placed[t]:
                falling = {"kind": "drop", "object": obj, "t_onset": t0, "t_seen": t, "fall": round(fall, 4),
                           "dist": round(sep, 4)}
            if falling is not None:
                speed = float(np.linalg.norm(pos[t] - pos[t - 1])) / params.control_dt if t else 0.0
                if placed[t]:
                    released = falling = None
                elif speed < params.settle_speed or t - falling["t_seen"] >= params.settle_steps:
                    out.append({**falling, "t_confirm": t})
                    released = falling = None
            elif t - t0 >= params.drop_track_steps:
                released = None
        if falling is not None:                       # still settling when the episode ended
            out.append({**falling, "t_confirm": n - 1})
    for obj in ew.targets:                            # a goal object knocked or flung off the table, held or not
        pos, placed = ew.pos[obj], ew.placed(obj)
        low = np.flatnonzero((pos[:, 2] < pos[0, 2] - params.off_table_fall) & ~placed)
        if not len(low):
            continue
        seen = int(low[0])
        speed = np.r_[0.0, np.linalg.norm(np.diff(pos, axis=0), axis=1)] / params.control_dt
        t0 = seen
        while t0 > 0 and speed[t0] > params.settle_speed:
            t0 -= 1
        if any(e["object"] == obj and e["t_onset"] <= seen <= e["t_confirm"] + params.drop_track_steps for e in out):
            continue                                  # the release of a held object already says it
        rest = next((t for t in range(seen + 1, n) if speed[t] < params.settle_speed
                     or t - seen >= params.settle_steps), n - 1)
        out.append({"kind": "drop", "object": obj, "t_onset": t0, "t_seen": seen, "off_table": True,
                    "fall": round(float(pos[0, 2] - pos[seen, 2]), 4),
                    "dist": round(float(np.linalg.norm(pos[seen] - ew.eef[seen])), 4), "t_confirm": int(rest)})
    for ev in out:
        later = slice(ev["t_confirm"] + 1, n)
        ev["recovered"] = bool(ew.held(ev["object"], params)[later].any() or ew.placed(ev["object"])[later].any())
    return out


def wrong_object_events(ew: EpisodeWorld, improved: np.ndarray, params: DetectorParams) -> list[dict]:
    """Grasps of movable objects the goal does not place: onset at the first finger contact that
    led to the grasp, confirmation at the grasp."""
    out = []
    for obj in ew.objects:
        if obj in ew.targets:
            continue
        held = ew.held(obj, params)
        starts = [t for t in range(ew.n) if held[t] and (t == 0 or not held[t - 1])]
        for tg in starts:
            t0 = tg
            while t0 > 0 and obj in ew.touch[t0 - 1]:
                t0 -= 1
            rel = next((t for t in range(tg + 1, ew.n) if not held[t]), None)
            out.append({"kind": "wrong_object", "object": obj, "t_onset": int(t0), "t_confirm": int(tg),
                        "recovered": bool(rel is not None and improved[rel + 1:].any())})
    return out


def detect_episode(ew: EpisodeWorld, success: bool, aborted: bool, params: DetectorParams) -> dict:
    """Events and the failure of one episode.

    Returns ``{"events": [...], "failure": {"kind", "t_onset", "t_confirm"} or None,
    "improved": (n,) bool}`` (module docstring: which event is the failure, censoring)."""
    improved = progress_steps(ew, params)
    events = stall_events(improved, params) + drop_events(ew, params) + wrong_object_events(ew, improved, params)
    events.sort(key=lambda e: (e["t_onset"], e["t_confirm"], e["kind"]))
    failure = None
    if not success:
        cands = [e for e in events if e["kind"] in ("wrong_object", "drop") and not e["recovered"]] or \
            [e for e in events if e["kind"] == "goal_drift"]
        if cands:
            first = min(cands, key=lambda e: (e["t_onset"], _PRIORITY[e["kind"]], e["t_confirm"]))
            failure = {"kind": first["kind"], "t_onset": int(first["t_onset"]), "t_confirm": int(first["t_confirm"])}
        elif not aborted:
            pauses = [e for e in events if e["kind"] == PAUSE]
            longest = max(pauses, key=lambda e: (e["t_end"] - e["t_onset"], -e["t_onset"])) if pauses else None
            onset = int(longest["t_onset"]) if longest else ew.n - 1
            failure = {"kind": TIMEOUT, "t_onset": onset, "t_confirm": ew.n - 1}
            events.append({"kind": TIMEOUT, "t_onset": onset, "t_confirm": ew.n - 1, "recovered": False})
    return {"events": events, "failure": failure, "improved": improved}


# ---------------------------------------------------------------------------------------------
# every episode of a set of shards
# ---------------------------------------------------------------------------------------------
#: columns :func:`failure_times` adds to the episodes table
EVENT_COLUMNS = ["failure_t", "failure_kind", "tau_onset", "tau_confirm", "events", "n_pauses",
                 "n_recovered_drops", "n_recovered_wrong"]


def episode_worlds(ts) -> dict:
    """{episode_id: EpisodeWorld} of every episode of a :class:`~earlywarn.traces.traceset.TraceSet`
    (each shard's world.parquet, checksum-verified; a shard without one is refused by the reader)."""
    out = {}
    for i in range(len(ts.paths)):
        world = ts.world(i)
        spec = ts.manifests[i]["world"]
        st = ts.steps[ts.steps["shard"] == i]
        for eid, g in st.groupby("episode_id", sort=False):
            rows = g.sort_values("t")["row"].to_numpy()
            out[eid] = EpisodeWorld(world.iloc[rows].reset_index(drop=True), spec)
    return out


def given_failure_times(ts) -> pd.DataFrame:
    """``ts.episodes`` of imported shards (no world state to detect from) with :data:`EVENT_COLUMNS`
    from what the source gave: ``failure_t`` (onset and confirmation alike) and ``failure_kind``
    where it gave them, null otherwise (outcome-only sources: the label stage labels their failed
    episodes by outcome), no events."""
    eps = ts.episodes.copy()
    ft = pd.to_numeric(eps["failure_t"], errors="coerce") if "failure_t" in eps.columns else pd.Series(np.nan, eps.index)
    ft = ft.where(~eps["success"].astype(bool))
    for c in ("failure_t", "tau_onset", "tau_confirm"):
        eps[c] = ft.astype("Int64")
    kind = eps["failure_kind"] if "failure_kind" in eps.columns else pd.Series(None, eps.index, dtype=object)
    eps["failure_kind"] = kind.where(~eps["success"].astype(bool), None)
    eps["events"] = "[]"
    for c in ("n_pauses", "n_recovered_drops", "n_recovered_wrong"):
        eps[c] = 0
    return eps


def failure_times(ts, params: DetectorParams, tau: str = "onset", worlds: dict | None = None) -> pd.DataFrame:
    """``ts.episodes`` with :data:`EVENT_COLUMNS`: ``failure_t`` = the failure's onset or
    confirmation (``tau``), ``failure_kind``, both times, every event as JSON and the counts of
    recovered events (successful episodes: no τ, their events kept)."""
    if tau not in TAU_MODES:
        raise ValueError(f"labels.tau = {tau!r} is not allowed (allowed values: {', '.join(TAU_MODES)})")
    worlds = worlds if worlds is not None else episode_worlds(ts)
    eps = ts.episodes.copy()
    recs = []
    for e in eps.itertuples():
        res = detect_episode(worlds[e.episode_id], bool(e.success), bool(getattr(e, "aborted", False) or False),
                             params)
        f = res["failure"]
        evs = res["events"]
        recs.append({
            "failure_t": None if f is None else f["t_onset" if tau == "onset" else "t_confirm"],
            "failure_kind": None if f is None else f["kind"],
            "tau_onset": None if f is None else f["t_onset"],
            "tau_confirm": None if f is None else f["t_confirm"],
            "events": json.dumps(evs, sort_keys=True),
            "n_pauses": sum(ev["kind"] == PAUSE for ev in evs),
            "n_recovered_drops": sum(ev["kind"] == "drop" and ev["recovered"] for ev in evs),
            "n_recovered_wrong": sum(ev["kind"] == "wrong_object" and ev["recovered"] for ev in evs)})
    add = pd.DataFrame(recs, index=eps.index, columns=EVENT_COLUMNS)
    for c in ("failure_t", "tau_onset", "tau_confirm"):
        add[c] = add[c].astype("Int64")
    for c in EVENT_COLUMNS:
        eps[c] = add[c]
    return eps
