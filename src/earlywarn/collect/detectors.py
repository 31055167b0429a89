"""Failure-event detectors (the study's heuristics, with its flaws 1-3 fixed).

Per control step the detector reads a :class:`WorldState` (real object body positions, the
end-effector position, which objects both finger pads hold, which targets already satisfy
their goal predicates) and emits events:

- ``wrong_object``: the gripper starts holding a movable object that is not a target of the
  task's BDDL goal predicates (flaw 1: targets come from the goal, not from name matching);
- ``drop``: an object that was held has fallen more than ``drop_fall`` (0.06 m) below its
  height at release and is more than ``drop_dist`` (0.12 m) from the end effector, and it did
  not land in its goal (a placed target is not a drop);
- ``goal_drift``: over ``drift_window`` (25) steps the distance from the end effector to the
  nearest unplaced target improved by less than ``drift_min`` (0.015 m); evaluated only
  while no target is held and some target is not yet placed (flaw 3);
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


@dataclass
class WorldState:
    """Privileged state after one control step.

    eef : (3,) end-effector position.
    positions : {object: (3,)} real body positions of the movable objects.
    held : set of objects between both finger pads.
    placed : {target: bool}, all goal predicates of the target hold.
    """

    eef: np.ndarray
    positions: dict
    held: set = field(default_factory=set)
    placed: dict = field(default_factory=dict)


def read_state(env, targets_preds: dict) -> WorldState:
    """WorldState from a :class:`earlywarn.collect.env.LiberoEnv` (``targets_preds``:
    {target: [goal predicates naming it]})."""
    placed = {t: all(env.eval_predicate(p) for p in preds) for t, preds in targets_preds.items()}
    return WorldState(eef=env.eef_pos(), positions=env.object_positions(), held=set(env.grasped()),
                      placed=placed)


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
    drop_track_steps : how many steps after a release an object is watched for a drop.
    """

    def __init__(self, targets, objects, drop_fall=DROP_FALL, drop_dist=DROP_DIST,
                 drift_window=DRIFT_WINDOW, drift_min=DRIFT_MIN, drop_track_steps=40):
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
        self.reset()

    def reset(self) -> None:
        self.events: list = []
        self._held: set = set()
        self._hold_z: dict = {}          # object -> z at its last held step
        self._released: dict = {}        # object -> (release step, z at release)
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
        for obj in self._held - held:
            if obj in self._hold_z:
                self._released[obj] = (int(t), self._hold_z.pop(obj))
        for obj in sorted(self._released):
            t0, z0 = self._released[obj]
            pos = np.asarray(s.positions[obj])
            fall = z0 - float(pos[2])
            sep = float(np.linalg.norm(pos - np.asarray(s.eef)))
            if fall > self.drop_fall and sep > self.drop_dist and not s.placed.get(obj, False):
                new.append({"kind": "drop", "t": int(t), "object": obj,
                            "fall": round(fall, 4), "dist": round(sep, 4)})
                del self._released[obj]
            elif t - t0 >= self.drop_track_steps:
                del self._released[obj]
        self._held = held
        # goal_drift: only while no target is held and some target is not yet placed
        open_targets = tuple(x for x in self.targets if not s.placed.get(x, False))
        target_held = any(x in held for x in self.targets)
        key = open_targets if (open_targets and not target_held) else None
        if key != self._drift_key:
            self._dist.clear()
            self._drift_key = key
        if key is not None:
            eef = np.asarray(s.eef)
            d = min(float(np.linalg.norm(np.asarray(s.positions[x]) - eef)) for x in key)
            self._dist.append(d)
            if len(self._dist) == self.drift_window + 1:
                gain = self._dist[0] - self._dist[-1]
                if gain < self.drift_min:
                    new.append({"kind": "goal_drift", "t": int(t), "improvement": round(gain, 4),
                                "target_dist": round(d, 4)})
                    self._dist.clear()
                    self._dist.append(d)
        self.events.extend(new)
        return new

    def end(self, t_last: int, success: bool, timed_out: bool) -> None:
        """Close the episode: a failed episode that ran to ``max_steps`` gets a timeout event."""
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
