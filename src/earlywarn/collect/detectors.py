"""Failure-event detectors (the study's heuristics, with its flaws 1-3 fixed).

Per control step the detector reads a :class:`WorldState` (real object body positions, the
end-effector position, which objects the gripper holds — both finger pads on it and the fingers
closed below the grasp width —, which targets already satisfy their goal predicates, where each
target's goal destination is) and emits events:

- ``wrong_object``: the gripper starts holding a movable object that is not a target of the
  task's BDDL goal predicates (flaw 1: targets come from the goal, not from name matching);
- ``drop``: an object that was held has fallen more than ``drop_fall`` (0.06 m) below its
  height at release and is more than ``drop_dist`` (0.12 m) from the end effector, and, once it
  has come to rest (slower than ``settle_speed``, or ``settle_steps`` later at the latest), it is
  neither held again nor in its goal: a mug released above its plate that lands on it is a
  placement, not a drop. The event's step is the one where the fall was first seen;
- ``goal_drift``: over ``drift_window`` (25) steps the distance to go improved by less than
  ``drift_min`` (0.015 m). The distance to go is, while a target is held, from the held target
  to its goal destination (a stall while carrying); otherwise from the end effector to the
  nearest unplaced target (flaw 3: the distance from the hand to an object it carries does not
  shrink, and must not count);
- ``timeout``: the episode ended at ``max_steps`` without success.

Positions are real body positions (flaw 2: never the ``{obj}_to_robot0_eef_pos`` keys).
τ (:func:`failure_time`) is the step of the first wrong_object / drop / goal_drift event of a
failed episode, else its last step (timeout). Successful episodes keep their events (audit)
but get no τ.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

EVENT_KINDS = ("wrong_object", "drop", "goal_drift")
TIMEOUT = "timeout"

#: the study's thresholds
DROP_FALL = 0.06
DROP_DIST = 0.12
DRIFT_WINDOW = 25
DRIFT_MIN = 0.015
#: a dropped object has come to rest below this speed (m/s), or at the latest this many steps on
SETTLE_SPEED = 0.02
SETTLE_STEPS = 15
#: seconds per control step (LIBERO's control_freq is 20 Hz)
CONTROL_DT = 0.05
#: the fingers (mean |finger joint|, m) are closed on an object below this width (fully open: ~0.039)
GRASP_WIDTH = 0.036


@dataclass
class WorldState:
    """Privileged state after one control step.

    eef : (3,) end-effector position.
    positions : {object: (3,)} real body positions of the movable objects.
    held : set of objects the gripper holds (both finger pads on it, fingers closed).
    placed : {target: bool}, all goal predicates of the target hold.
    goals : {target: (3,)} position of the target's goal destination (region site or object).
    """

    eef: np.ndarray
    positions: dict
    held: set = field(default_factory=set)
    placed: dict = field(default_factory=dict)
    goals: dict = field(default_factory=dict)


def read_state(env, targets_preds: dict) -> WorldState:
    """WorldState from a :class:`earlywarn.collect.env.LiberoEnv` (``targets_preds``:
    {target: [goal predicates naming it]}). An object counts as held only while both finger
    pads touch it and the fingers are closed below :data:`GRASP_WIDTH` (pads merely resting on
    it with the gripper open do not hold it)."""
    placed = {t: all(env.eval_predicate(p) for p in preds) for t, preds in targets_preds.items()}
    held = set(env.grasped()) if env.finger_width() < GRASP_WIDTH else set()
    goals = {t: env.destination(preds[0][2]) for t, preds in targets_preds.items() if preds}
    return WorldState(eef=env.eef_pos(), positions=env.object_positions(), held=held, placed=placed,
                      goals=goals)


def target_predicates(goal: list, targets: list) -> dict:
    """{target: [binary goal predicates whose first argument is the target]}."""
    return {t: [list(p) for p in goal if len(p) == 3 and p[1] == t] for t in targets}


class EventDetector:
    """Stateful per-episode detector.

    Parameters
    ----------
    targets : target objects (BDDL goal predicates).
    objects : all movable objects of the scene.
    drop_fall, drop_dist, drift_window, drift_min : thresholds (the study's defaults).
    settle_speed, settle_steps : when a fallen object counts as at rest (confirming a drop).
    drop_track_steps : how many steps after a release an object is watched for a drop.
    """

    def __init__(self, targets, objects, drop_fall=DROP_FALL, drop_dist=DROP_DIST,
                 drift_window=DRIFT_WINDOW, drift_min=DRIFT_MIN, drop_track_steps=40,
                 settle_speed=SETTLE_SPEED, settle_steps=SETTLE_STEPS):
        self.targets = list(targets)
        self.objects = list(objects)
        if not self.targets:
            raise ValueError("detectors: the task has no target object in its goal predicates")
        unknown = [t for t in self.targets if t not in self.objects]
        if unknown:
            raise ValueError(f"detectors: targets {unknown} are not movable objects of the scene")
        self.drop_fall, self.drop_dist = float(drop_fall), float(drop_dist)
        self.drift_window, self.drift_min = int(drift_window), float(drift_min)
        self.drop_track_steps = int(drop_track_steps)
        self.settle_speed, self.settle_steps = float(settle_speed), int(settle_steps)
        self.reset()

    def reset(self) -> None:
        self.events: list = []
        self._held: set = set()
        self._hold_z: dict = {}          # object -> z at its last held step
        self._released: dict = {}        # object -> (release step, z at release)
        self._falling: dict = {}         # object -> the drop event it will be once at rest
        self._prev: dict = {}            # object -> position at the previous step
        self._dist: deque = deque(maxlen=self.drift_window + 1)
        self._drift_key = None

    def update(self, t: int, s: WorldState) -> list:
        """Events at control step ``t`` (each ``{"kind", "t", ...}``); also appended to
        ``self.events``."""
        new = []
        held = set(s.held)
        # wrong_object: a grasp starts on a non-target movable object
        for obj in sorted(held - self._held):
            if obj not in self.targets:
                new.append({"kind": "wrong_object", "t": int(t), "object": obj})
        # drop bookkeeping
        for obj in held:
            self._hold_z[obj] = float(s.positions[obj][2])
            self._released.pop(obj, None)
            self._falling.pop(obj, None)
        for obj in self._held - held:
            if obj in self._hold_z:
                self._released[obj] = (int(t), self._hold_z.pop(obj))
        for obj in sorted(self._released):
            t0, z0 = self._released[obj]
            pos = np.asarray(s.positions[obj])
            fall = z0 - float(pos[2])
            sep = float(np.linalg.norm(pos - np.asarray(s.eef)))
            if obj not in self._falling and fall > self.drop_fall and sep > self.drop_dist \
                    and not s.placed.get(obj, False):
                self._falling[obj] = {"kind": "drop", "t": int(t), "object": obj,
                                      "fall": round(fall, 4), "dist": round(sep, 4)}
            if obj in self._falling:                  # confirmed once at rest, unless it landed in its goal
                prev = self._prev.get(obj, pos)
                speed = float(np.linalg.norm(pos - prev)) / CONTROL_DT
                if s.placed.get(obj, False):
                    del self._falling[obj]
                    del self._released[obj]
                elif speed < self.settle_speed or t - self._falling[obj]["t"] >= self.settle_steps:
                    new.append(self._falling.pop(obj))
                    del self._released[obj]
            elif t - t0 >= self.drop_track_steps:
                del self._released[obj]
        self._prev = {o: np.asarray(p, float) for o, p in s.positions.items()}
        self._held = held
        # goal_drift: the distance to go -- held target to its goal while carrying, else the hand
        # to the nearest unplaced target -- improved by less than drift_min over the window
        open_targets = tuple(x for x in self.targets if not s.placed.get(x, False))
        carried = [x for x in self.targets if x in held and x in s.goals]
        if carried:
            key = ("carry", carried[0])
            d = float(np.linalg.norm(np.asarray(s.positions[carried[0]]) - np.asarray(s.goals[carried[0]])))
        elif open_targets and not any(x in held for x in self.targets):
            key = ("reach", open_targets)
            eef = np.asarray(s.eef)
            d = min(float(np.linalg.norm(np.asarray(s.positions[x]) - eef)) for x in open_targets)
        else:
            key, d = None, None
        if key != self._drift_key:
            self._dist.clear()
            self._drift_key = key
        if key is not None:
            self._dist.append(d)
            if len(self._dist) == self.drift_window + 1:
                gain = self._dist[0] - self._dist[-1]
                if gain < self.drift_min:
                    new.append({"kind": "goal_drift", "t": int(t), "improvement": round(gain, 4),
                                "target_dist": round(d, 4), "while": key[0]})
                    self._dist.clear()
                    self._dist.append(d)
        self.events.extend(new)
        return new

    def end(self, t_last: int, success: bool, timed_out: bool) -> None:
        """Close the episode: a fall still settling at the end is a drop (nothing held or placed it
        since); a failed episode that ran to ``max_steps`` gets a timeout event."""
        for obj in sorted(self._falling):
            self.events.append(self._falling.pop(obj))
        if timed_out and not success:
            self.events.append({"kind": TIMEOUT, "t": int(t_last)})


def failure_time(events: list, success: bool, n_steps: int, aborted: bool = False):
    """(τ, kind) of an episode; ``(None, None)`` for successes.

    The first wrong_object / drop / goal_drift event gives τ; without one, a failed episode
    gets its last step as a timeout, unless it was aborted by an online warning (then no τ:
    the monitor's own trigger must not become the failure time, flaw 5)."""
    if success:
        return None, None
    for ev in sorted(events, key=lambda e: e["t"]):
        if ev["kind"] in EVENT_KINDS:
            return int(ev["t"]), ev["kind"]
    if aborted:
        return None, None
    return int(n_steps) - 1, TIMEOUT
