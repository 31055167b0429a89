"""Failure-event detectors: unit rules on synthetic states, then real LIBERO-10 scenes driven by
scripted OSC actions (physics only, no rendering) that provoke each event at a known step.

The scene is task 0 ("put both the alphabet soup and the tomato sauce in the basket"): targets
alphabet_soup_1 and tomato_sauce_1 come from its BDDL goal predicates (flaw 1), cream_cheese_1
is a non-target movable object. Task 4 (two mugs onto two plates) checks that a mug released
above its plate is a placement, not a drop, and every default task that the expert's carries and
placements raise no event.
"""
from __future__ import annotations

import numpy as np
import pytest

from helpers_rollout import Scripted, tiny_config

from earlywarn.collect.detectors import (DRIFT_WINDOW, SETTLE_STEPS, EventDetector, WorldState, failure_time,
                                         read_state, target_predicates)


# ---------------------------------------------------------------------------------------------
# unit rules (synthetic world states)
# ---------------------------------------------------------------------------------------------
def _ws(eef, pos, held=(), placed=None, goals=None):
    return WorldState(np.asarray(eef, float), {k: np.asarray(v, float) for k, v in pos.items()},
                      set(held), placed or {}, {k: np.asarray(v, float) for k, v in (goals or {}).items()})


def test_carrying_is_judged_by_the_held_target_to_its_goal():
    det = EventDetector(["a", "b"], ["a", "b", "c"])
    goals = {"a": [0.5, 0, 0.9], "b": [0.5, 0.2, 0.9]}
    for t in range(60):                       # carrying a toward its goal, 1 mm per step: no stall
        det.update(t, _ws([0, 0, 1], {"a": [0.001 * t, 0, 0.95], "b": [1, 0, 0], "c": [0, 1, 0]}, held={"a"},
                          goals=goals))
    assert det.events == []
    det.reset()
    for t in range(60):                       # holding a still: the hand-to-a distance never counts
        det.update(t, _ws([0, 0, 1], {"a": [0, 0, 0.95], "b": [1, 0, 0], "c": [0, 1, 0]}, held={"a"},
                          goals=goals))
    assert [(e["t"], e["while"]) for e in det.events] == [(DRIFT_WINDOW, "carry"), (2 * DRIFT_WINDOW, "carry")]


def test_no_drift_once_every_target_is_placed():
    det = EventDetector(["a", "b"], ["a", "b", "c"])
    for t in range(60):                       # both targets placed: nothing left to approach
        det.update(t, _ws([0, 0, 1], {"a": [1, 0, 0], "b": [1, 0, 0], "c": [0, 1, 0]},
                          placed={"a": True, "b": True}))
    assert det.events == []
    det.reset()
    for t in range(60):                       # a placed, b not: drift toward b counts
        det.update(t, _ws([0, 0, 1], {"a": [1, 0, 0], "b": [1, 0, 0], "c": [0, 1, 0]},
                          placed={"a": True, "b": False}))
    assert [e["t"] for e in det.events] == [DRIFT_WINDOW, 2 * DRIFT_WINDOW]


def test_drift_uses_improvement_over_the_window():
    det = EventDetector(["a"], ["a"])
    for t in range(40):                       # approaching 1 mm per step: 2.5 cm per window
        det.update(t, _ws([0, 0, 1.0 - 0.001 * t], {"a": [0, 0, 0]}))
    assert det.events == []
    det.reset()
    for t in range(40):                       # 0.5 mm per step: 1.25 cm < 1.5 cm
        det.update(t, _ws([0, 0, 1.0 - 0.0005 * t], {"a": [0, 0, 0]}))
    assert [e["kind"] for e in det.events] == ["goal_drift"] and det.events[0]["t"] == DRIFT_WINDOW


def test_drop_rules():
    det = EventDetector(["a"], ["a", "c"])
    det.update(0, _ws([0, 0, 1.0], {"a": [0, 0, 0.95], "c": [1, 1, 0]}, held={"a"}))
    det.update(1, _ws([0, 0, 1.0], {"a": [0, 0, 0.93], "c": [1, 1, 0]}))          # released
    det.update(2, _ws([0, 0, 1.0], {"a": [0, 0, 0.85], "c": [1, 1, 0]}))          # fell 0.10, 0.15 away
    assert det.events == []                    # still falling: not confirmed yet
    det.update(3, _ws([0, 0, 1.0], {"a": [0, 0, 0.80], "c": [1, 1, 0]}))
    det.update(4, _ws([0, 0, 1.0], {"a": [0, 0, 0.80], "c": [1, 1, 0]}))          # at rest, not in its goal
    assert [(e["kind"], e["t"], e["object"]) for e in det.events] == [("drop", 2, "a")]
    det.reset()                                # looks dropped in mid-air, then lands in its goal (a mug
    det.update(0, _ws([0, 0, 1.0], {"a": [0, 0, 0.95], "c": [1, 1, 0]}, held={"a"}))   # onto its plate)
    det.update(1, _ws([0, 0, 1.0], {"a": [0, 0, 0.85], "c": [1, 1, 0]}))
    det.update(2, _ws([0, 0, 1.0], {"a": [0, 0, 0.80], "c": [1, 1, 0]}, placed={"a": True}))
    det.update(3, _ws([0, 0, 1.0], {"a": [0, 0, 0.80], "c": [1, 1, 0]}, placed={"a": True}))
    assert det.events == []
    det.reset()                                # still moving after settle_steps: confirmed then, at its step
    det.update(0, _ws([0, 0, 1.0], {"a": [0, 0, 0.95], "c": [1, 1, 0]}, held={"a"}))
    for t in range(1, SETTLE_STEPS + 3):
        det.update(t, _ws([0, 0, 1.0], {"a": [0.01 * t, 0, 0.95 - 0.1 * t], "c": [1, 1, 0]}))
    assert [(e["t"], e["object"]) for e in det.events] == [(1, "a")]
    det.reset()                                # picked up again while it rolls: no drop
    det.update(0, _ws([0, 0, 1.0], {"a": [0, 0, 0.95], "c": [1, 1, 0]}, held={"a"}))
    det.update(1, _ws([0, 0, 1.0], {"a": [0, 0, 0.85], "c": [1, 1, 0]}))
    det.update(2, _ws([0, 0, 0.86], {"a": [0, 0.05, 0.80], "c": [1, 1, 0]}, held={"a"}))
    det.update(3, _ws([0, 0, 0.86], {"a": [0, 0.05, 0.80], "c": [1, 1, 0]}, held={"a"}))
    assert det.events == []
    det.reset()                                # released into its goal: not a drop
    det.update(0, _ws([0, 0, 1.0], {"a": [0, 0, 0.95], "c": [1, 1, 0]}, held={"a"}))
    det.update(1, _ws([0, 0, 1.0], {"a": [0, 0, 0.80], "c": [1, 1, 0]}, placed={"a": True}))
    assert det.events == []
    det.reset()                                # falls but stays close to the gripper: not a drop
    det.update(0, _ws([0, 0, 1.0], {"a": [0, 0, 0.95], "c": [1, 1, 0]}, held={"a"}))
    det.update(1, _ws([0, 0, 0.90], {"a": [0, 0, 0.85], "c": [1, 1, 0]}))
    assert det.events == []


def test_wrong_object_only_for_non_targets_once_per_grasp():
    det = EventDetector(["a"], ["a", "c"])
    pos = {"a": [0, 0, 0], "c": [0.01, 0, 0]}
    det.update(0, _ws([0, 0, 0], pos, held={"a"}))
    det.update(1, _ws([0, 0, 0], pos, held={"c"}))
    det.update(2, _ws([0, 0, 0], pos, held={"c"}))
    assert [(e["kind"], e["t"], e["object"]) for e in det.events] == [("wrong_object", 1, "c")]


def test_failure_time_rules():
    evs = [{"kind": "drop", "t": 9}, {"kind": "goal_drift", "t": 4}]
    assert failure_time(evs, success=False, n_steps=20) == (4, "goal_drift")
    assert failure_time(evs, success=True, n_steps=20) == (None, None)     # events kept, no tau
    assert failure_time([], success=False, n_steps=20) == (19, "timeout")
    assert failure_time([], success=False, n_steps=20, aborted=True) == (None, None)
    assert failure_time(evs, success=False, n_steps=20, aborted=True) == (4, "goal_drift")
    with pytest.raises(ValueError, match="no target"):
        EventDetector([], ["a"])
    with pytest.raises(ValueError, match="not movable"):
        EventDetector(["zz"], ["a"])


# ---------------------------------------------------------------------------------------------
# real LIBERO scenes, scripted actions
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    from earlywarn.collect.env import LiberoEnv
    env = LiberoEnv(tiny_config(), task_id=0, render=False)
    yield env
    env.close()


class Run:
    """One scripted episode: the detector under test sees every step; the test keeps its own
    log of the privileged state to compute the expected event steps independently."""

    def __init__(self, env, reset_id=0):
        self.env = env
        env.reset(reset_id, seed=7)
        self.preds = target_predicates(env.task.goal, env.task.targets)
        self.det = EventDetector(env.task.targets, env.task.objects)
        self.log = []
        self.s = Scripted(env, self.on_step)

    def on_step(self, t):
        st = read_state(self.env, self.preds)
        self.det.update(t, st)
        self.log.append(st)

    def kinds(self, kind):
        return [e for e in self.det.events if e["kind"] == kind]


@pytest.mark.libero
def test_task_targets_come_from_the_bddl_goal(scene):
    assert scene.task.targets == ["alphabet_soup_1", "tomato_sauce_1"]
    assert scene.task.goal_regions == {"alphabet_soup_1": ["basket_1_contain_region"],
                                       "tomato_sauce_1": ["basket_1_contain_region"]}
    pos = scene.object_positions()
    assert set(pos) == set(scene.task.objects)          # real bodies, no *_to_robot0_eef_pos keys
    assert not any("eef" in k for k in pos)


@pytest.mark.libero
def test_grasping_the_wrong_object_fires_wrong_object_at_the_grasp(scene):
    r = Run(scene)
    r.s.grasp("cream_cheese_1")
    first = next(t for t, st in enumerate(r.log) if "cream_cheese_1" in st.held)
    wrong = r.kinds("wrong_object")
    assert [(e["t"], e["object"]) for e in wrong] == [(first, "cream_cheese_1")]
    assert "cream_cheese_1" in scene.grasped()          # still held after the lift


@pytest.mark.libero
def test_lift_and_release_high_fires_drop(scene):
    r = Run(scene)
    r.s.grasp("alphabet_soup_1", lift=0.25)
    assert "alphabet_soup_1" in scene.grasped()
    t_release0 = r.s.t
    r.s.hold(25, gripper=-1.0)
    held_t = [t for t, st in enumerate(r.log) if "alphabet_soup_1" in st.held]
    z_hold = r.log[held_t[-1]].positions["alphabet_soup_1"][2]
    expect = next(t for t in range(held_t[-1] + 1, len(r.log))
                  if z_hold - r.log[t].positions["alphabet_soup_1"][2] > 0.06
                  and np.linalg.norm(r.log[t].positions["alphabet_soup_1"] - r.log[t].eef) > 0.12)
    drops = r.kinds("drop")
    assert [(e["t"], e["object"]) for e in drops] == [(expect, "alphabet_soup_1")]
    assert t_release0 <= held_t[-1] < expect <= held_t[-1] + 5    # within 5 steps of leaving the hand
    assert r.kinds("wrong_object") == []
    # lifting it 25 cm straight up is no progress toward the basket: a stall while carrying,
    # judged by the can's distance to its goal, never the hand's to the can it holds (flaw 3)
    assert all(e["while"] == "carry" for e in r.kinds("goal_drift") if held_t[0] <= e["t"] <= held_t[-1])


@pytest.mark.libero
def test_hovering_fires_goal_drift_after_the_window(scene):
    r = Run(scene)
    r.s.hold(DRIFT_WINDOW + 5, gripper=-1.0)
    drift = r.kinds("goal_drift")
    assert [e["t"] for e in drift] == [DRIFT_WINDOW]
    assert drift[0]["improvement"] < 0.015
    assert r.kinds("drop") == [] and r.kinds("wrong_object") == []


@pytest.mark.libero
def test_sensible_motion_fires_nothing(scene):
    r = Run(scene)
    r.s.grasp("alphabet_soup_1", lift=0.10)             # approach, grasp and lift the target
    assert "alphabet_soup_1" in scene.grasped()
    goal = scene.destination("basket_1_contain_region")
    here = scene.eef_pos()
    step = (goal[:2] - here[:2]) / np.linalg.norm(goal[:2] - here[:2]) * 0.08
    r.s.goto(here + [step[0], step[1], 0.0])            # carry it 8 cm toward the basket ...
    r.s.goto(scene.eef_pos() - [0, 0, 0.095], tol=0.01)  # ... put it back down gently ...
    r.s.hold(8, gripper=-1.0)                           # ... and let go
    r.s.goto(scene.eef_pos() + [0, 0, 0.05])            # move up a little
    assert len(r.log) > 40
    assert r.det.events == [], r.det.events


@pytest.mark.libero
def test_a_stall_while_carrying_fires_goal_drift(scene):
    r = Run(scene)
    r.s.grasp("alphabet_soup_1", lift=0.10)
    t_hold = r.s.t
    r.s.hold(DRIFT_WINDOW + 6, gripper=1.0)             # holds the can still, going nowhere
    first_held = next(t for t, st in enumerate(r.log) if "alphabet_soup_1" in st.held)
    drift = r.kinds("goal_drift")
    assert len(drift) == 1 and drift[0]["while"] == "carry", r.det.events
    assert first_held + DRIFT_WINDOW <= drift[0]["t"] <= t_hold + DRIFT_WINDOW
    assert drift[0]["improvement"] < 0.015 and r.kinds("drop") == []


@pytest.fixture(scope="module")
def mugs():
    from earlywarn.collect.env import LiberoEnv
    env = LiberoEnv(tiny_config(tasks=(4,)), task_id=4, render=False)
    yield env
    env.close()


def _expert_events(env, reset_id, **kw):
    from helpers_rollout import expert_run

    preds = target_predicates(env.task.goal, env.task.targets)
    det = EventDetector(env.task.targets, env.task.objects)
    log = []

    def on_step(t):
        st = read_state(env, preds)
        det.update(t, st)
        log.append(st)

    ex = expert_run(env, reset_id, on_step=on_step, **kw)
    det.end(len(log) - 1, False, False)
    return det.events, log, ex


@pytest.mark.libero
@pytest.mark.parametrize("reset_id", [0, 1, 2])
def test_a_mug_released_above_its_plate_is_placed_not_dropped(mugs, reset_id):
    """The expert lets each mug go 10 cm above its plate: it falls (> 6 cm, > 12 cm from the
    hand: the study's drop criteria) and lands on the plate. No drop, unless it ends off its
    plate (benchmarks/detectors.py runs 20 init states)."""
    events, log, _ = _expert_events(mugs, reset_id, release_above=0.10)
    falls = [t for t in range(1, len(log)) for m in mugs.task.targets
             if m in log[t - 1].held and m not in log[t].held]
    assert falls, "no mug was released"
    for ev in (e for e in events if e["kind"] == "drop"):
        assert not log[-1].placed[ev["object"]], ev           # a drop that ended placed is false
    placed = [m for m in mugs.task.targets if log[-1].placed[m]]
    assert placed, "neither mug landed on its plate"
    assert not [e for e in events if e["kind"] == "drop" and e["object"] in placed]


@pytest.mark.libero
def test_a_mug_let_go_high_over_the_table_is_a_drop_within_5_steps(mugs):
    events, log, ex = _expert_events(mugs, 0, until=lambda ex: ex.phase == "PickPlace:carry")
    mug = next(m for m in mugs.task.targets if m in log[-1].held)
    s = Scripted(mugs, gripper=1.0)
    t0 = len(log)
    det = EventDetector(mugs.task.targets, mugs.task.objects)
    preds = target_predicates(mugs.task.goal, mugs.task.targets)
    trace = []

    def on_step(t):
        st = read_state(mugs, preds)
        det.update(t0 + t, st)
        trace.append(st)
    s.on_step = on_step
    s.goto(mugs.eef_pos() + [0, 0, 0.15])               # up, away from both plates
    t_open = t0 + s.t
    s.hold(SETTLE_STEPS + 10, gripper=-1.0)             # open: it falls to the table
    left = t0 + max(i for i, st in enumerate(trace) if mug in st.held) + 1   # first step out of the hand
    drops = [e for e in det.events if e["kind"] == "drop"]
    assert [e["object"] for e in drops] == [mug]
    assert t_open <= left <= drops[0]["t"] <= left + 5, (t_open, left, drops)


def _default_tasks():
    from earlywarn.config import load_config
    return load_config()["env"]["tasks"]


@pytest.mark.libero
@pytest.mark.parametrize("task", _default_tasks())
def test_the_experts_own_episodes_raise_no_false_drop_or_wrong_object(task):
    """On every task of the default study the expert's grasps, carries and placements (init
    state 0) raise no wrong_object, and a drop only for an object that ends outside its goal."""
    from earlywarn.collect.env import LiberoEnv
    env = LiberoEnv(tiny_config(tasks=(task,)), task_id=task, render=False)
    try:
        events, log, _ = _expert_events(env, 0)
    finally:
        env.close()
    assert not [e for e in events if e["kind"] == "wrong_object"], events
    for ev in (e for e in events if e["kind"] == "drop"):
        assert not log[-1].placed.get(ev["object"], False), ev
