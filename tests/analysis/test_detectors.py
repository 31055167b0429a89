"""The label stage's failure detectors: the progress ratchet and every event rule on synthetic
world rows, then real LIBERO-10 scenes driven by scripted OSC actions and by the scripted
expert (physics only), whose world rows the rollout's own reader records
(``LiberoEnv.world_state``), each provoking an event at a known step.

The scene is task 0 ("put both the alphabet soup and the tomato sauce in the basket"): targets
alphabet_soup_1 and tomato_sauce_1 come from its BDDL goal predicates (flaw 1), cream_cheese_1
is a non-target movable object. Task 4 (two mugs onto two plates) checks that a mug released
above its plate is a placement, not a drop, and every default task that the expert's own
episodes end in success with no failure event.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from helpers_rollout import Scripted, tiny_config

from earlywarn.analysis.detectors import (DetectorParams, EpisodeWorld, detect_episode, earliest_tau,
                                          progress_detail, progress_steps)
from earlywarn.traces.shard import pos_columns, term_column

P = DetectorParams()
W = P.window


# ---------------------------------------------------------------------------------------------
# synthetic world rows
# ---------------------------------------------------------------------------------------------
def spec(n_terms=1, joint=False):
    terms = [{"i": i, "pred": ["on", f"o{i}", f"d{i}"], "kind": "on", "object": f"o{i}", "dest": f"d{i}", "unit": "m"}
             for i in range(n_terms)]
    if joint:
        terms.append({"i": n_terms, "pred": ["turnon", "knob"], "kind": "turnon", "object": "knob", "unit": "rad",
                      "joints": ["j"], "threshold": 0.5, "side": "above", "all": False})
    objs = [f"o{i}" for i in range(n_terms)] + ["x"]
    return {"objects": objs, "targets": [f"o{i}" for i in range(n_terms)], "terms": terms}


def world(sp, n, dist=None, reach=None, sat=None, grasp=None, touch=None, pos=None, eef=None, finger=None):
    """World rows of ``n`` steps: term arrays default constant (no progress), nothing held."""
    w = pd.DataFrame({"eef_x": np.zeros(n), "eef_y": np.zeros(n), "eef_z": np.ones(n)})
    if eef is not None:
        w[["eef_x", "eef_y", "eef_z"]] = np.asarray(eef, float)
    w["finger"] = 0.04 if finger is None else finger
    w["grasp"] = "" if grasp is None else grasp
    w["touch"] = w["grasp"] if touch is None else touch
    for o in sp["objects"]:
        p = (pos or {}).get(o, np.tile([0.5, 0.5, 0.9], (n, 1)))
        w[pos_columns(o)] = np.asarray(p, float)
    for j, term in enumerate(sp["terms"]):
        w[term_column(term["i"], "sat")] = np.zeros(n, bool) if sat is None or sat[j] is None else sat[j]
        w[term_column(term["i"], "dist")] = np.full(n, 0.4) if dist is None or dist[j] is None else dist[j]
        w[term_column(term["i"], "reach")] = np.full(n, 0.3) if reach is None or reach[j] is None else reach[j]
    return EpisodeWorld(w, sp)


def detect(ew, success=False, aborted=False, params=P):
    return detect_episode(ew, success, aborted, params)


def kinds(res):
    return [(e["kind"], e["t_onset"], e["t_confirm"], e["recovered"]) for e in res["events"]]


def test_slow_progress_accumulates_and_stops_at_the_last_improvement():
    n = 120
    d = np.maximum(0.6 - 0.004 * np.arange(n), 0.3)           # 4 mm a step until step 75, then flat
    ew = world(spec(), n, dist=[d])
    imp = progress_steps(ew, P)
    assert list(np.flatnonzero(imp)) == list(range(4, 76, 4))  # every 4th step: 1.6 cm > 1.5 cm tolerance
    res = detect(ew)
    # the stall is the failure: onset at the last improvement, confirmed a window later
    assert res["failure"] == {"kind": "goal_drift", "t_onset": 72, "t_confirm": 72 + W}
    assert kinds(res) == [("goal_drift", 72, 97, False)]
    assert earliest_tau("goal_drift", "onset", P) == 0 and earliest_tau("goal_drift", "confirm", P) == W


def test_a_drift_slower_than_the_tolerance_per_window_is_no_progress():
    # the audit's hand frozen beside the pudding: a real reach to 5 cm by step 40, then the
    # still hand's distance creeps 2 cm over 200 steps (0.1 mm a step)
    n = 300
    r = np.r_[np.linspace(0.3, 0.05, 40), 0.05 - 1e-4 * np.arange(1, 201), np.full(60, 0.03)]
    ew = world(spec(), n, reach=[r])
    imp = np.flatnonzero(progress_steps(ew, P))
    assert imp.max() < 40                                   # the creep never counts
    res = detect(ew)
    assert res["failure"]["kind"] == "goal_drift" and 35 <= res["failure"]["t_onset"] < 40
    assert not [e for e in res["events"] if e["kind"] == "pause"]
    # the same 2 cm made within a window is progress (the onset moves there)
    r2 = np.r_[np.linspace(0.3, 0.05, 40), np.full(100, 0.05), np.linspace(0.05, 0.03, 10), np.full(150, 0.03)]
    res2 = detect(world(spec(), n, reach=[r2]))
    assert 140 <= res2["failure"]["t_onset"] < 150
    assert [e["kind"] for e in res2["events"]] == ["pause", "goal_drift"]


def test_any_term_counts_and_a_new_predicate_resets_the_bests():
    n = 100
    sp = spec(2)
    reach0 = np.r_[np.linspace(0.3, 0.0, 20), np.zeros(80)]                  # the hand reaches o0 ...
    dist0 = np.r_[np.full(20, 0.4), np.linspace(0.4, 0.02, 20), np.full(60, 0.02)]   # ... carries it ...
    sat0 = np.arange(n) >= 40                                               # ... and places it at 40
    reach1 = np.r_[np.full(40, 0.5), np.linspace(0.7, 0.1, 30), np.full(30, 0.1)]    # then goes for o1 from 0.7 away
    ew = world(sp, n, dist=[dist0, None], reach=[reach0, reach1], sat=[sat0, None])
    level_up, gains = progress_detail(ew, P)
    assert list(np.flatnonzero(level_up)) == [40]
    assert gains[1:20, 0, 1].any() and gains[21:40, 0, 0].any()             # reach, then dist of o0
    # after the placement o1's reach counts from where the hand is (0.7 m), not from its best before
    assert gains[41:70, 1, 1].sum() >= 10
    res = detect(ew)
    assert res["failure"]["kind"] == "goal_drift" and 65 <= res["failure"]["t_onset"] <= 69
    assert not [e for e in res["events"] if e["kind"] == "pause"]


def test_a_stall_recovered_from_is_a_pause_never_tau():
    n = 110
    d = np.r_[np.linspace(0.6, 0.4, 10), np.full(40, 0.4), np.linspace(0.4, 0.0, 60)]
    sat = np.arange(n) == n - 1
    res = detect(world(spec(), n, dist=[d], sat=[sat]), success=True)
    pauses = [e for e in res["events"] if e["kind"] == "pause"]
    assert len(pauses) == 1 and pauses[0]["recovered"] and pauses[0]["t_confirm"] == pauses[0]["t_onset"] + W
    assert 8 <= pauses[0]["t_onset"] <= 9 and 50 <= pauses[0]["t_end"] <= 54
    assert res["failure"] is None                                          # success: events kept, no tau
    # the same episode failing later: the pause is still no failure, the final stall is
    res = detect(world(spec(), n + 30, dist=[np.r_[d[:100], np.full(40, d[99])]]))
    assert res["failure"]["kind"] == "goal_drift" and res["failure"]["t_onset"] > 90


def test_still_improving_at_the_step_limit_is_a_timeout():
    n = 60
    res = detect(world(spec(), n, dist=[np.linspace(1.2, 0.2, n)]))
    assert res["failure"] == {"kind": "timeout", "t_onset": n - 1, "t_confirm": n - 1}
    assert earliest_tau("timeout", "confirm", P) is None and earliest_tau("timeout", "onset", P) == 0


def test_a_timeout_began_at_its_longest_pause():
    # progress, a short pause, progress, a long hover, a re-approach just before the step limit
    d = np.r_[np.linspace(1.0, 0.8, 10), np.full(30, 0.8), np.linspace(0.8, 0.6, 10), np.full(120, 0.6),
              np.linspace(0.6, 0.5, 10)]
    n = len(d)
    res = detect(world(spec(), n, dist=[d]))
    pauses = sorted((e["t_end"] - e["t_onset"], e["t_onset"]) for e in res["events"] if e["kind"] == "pause")
    assert len(pauses) == 2 and pauses[-1][0] > 100
    assert res["failure"] == {"kind": "timeout", "t_onset": pauses[-1][1], "t_confirm": n - 1}
    assert 48 <= res["failure"]["t_onset"] <= 50


def test_hinge_terms_use_the_radian_tolerance():
    n = 80
    knob = np.maximum(0.5 - 0.03 * np.arange(n), 0.0)                       # 0.03 rad a step
    sp = spec(1, joint=True)
    ew = world(sp, n, dist=[None, knob])
    assert progress_detail(ew, P)[1][1:17, 1, 0].sum() >= 8                 # counted in rad (0.05)
    ew_m = world(sp, n, dist=[None, knob])
    _, g = progress_detail(ew_m, DetectorParams(tol_rad=0.2))
    assert g[:, 1, 0].sum() < 4                                            # a coarser tolerance counts less


def _drop_world(n=60, release=20, lands_in_goal=False, regrasp=None):
    """o0 held from 5 to release-1 at z 1.0 under the hand; let go, it falls 15 cm and rests; the
    hand rises."""
    sp = spec()
    t = np.arange(n)
    held = (t >= 5) & (t < release)
    if regrasp is not None:
        held |= t >= regrasp
    z = np.where(t < release, 1.0, np.maximum(1.0 - 0.05 * (t - release + 1), 0.85))
    pos = np.stack([np.full(n, 0.2), np.zeros(n), z], axis=1)
    eef = pos + [0, 0, 0.01]
    eef[t >= release, 2] = 1.01 + 0.03 * (t[t >= release] - release)
    if regrasp is not None:
        eef[t >= regrasp] = pos[t >= regrasp] + [0, 0, 0.01]
    sat = (t >= release + 3) & lands_in_goal
    d = np.where(t < release, np.linspace(0.6, 0.3, n), 0.3 + (1.0 - z))
    ew = world(sp, n, dist=[d], sat=[sat], grasp=np.where(held, "o0", ""), finger=np.where(held, 0.02, 0.04),
               pos={"o0": pos}, eef=eef)
    return ew


def test_a_drop_starts_at_the_release_and_is_confirmed_at_rest():
    res = detect(_drop_world())
    drops = [e for e in res["events"] if e["kind"] == "drop"]
    assert len(drops) == 1 and drops[0]["object"] == "o0" and not drops[0]["recovered"]
    d = drops[0]
    assert d["t_onset"] == 20 and d["t_seen"] == 21 and d["t_confirm"] > d["t_seen"]   # 10 cm down, 14 cm away at 21
    assert res["failure"]["kind"] == "drop" and res["failure"]["t_onset"] == 20
    assert earliest_tau("drop", "onset", P) == 1


def test_a_drop_that_lands_in_the_goal_or_is_picked_up_again_is_no_failure():
    res = detect(_drop_world(lands_in_goal=True))
    assert not [e for e in res["events"] if e["kind"] == "drop"]
    res = detect(_drop_world(regrasp=45))
    drops = [e for e in res["events"] if e["kind"] == "drop"]
    assert len(drops) == 1 and drops[0]["recovered"]                       # picked up again: reported
    assert res["failure"] is None or res["failure"]["kind"] != "drop"


def test_an_object_flung_off_the_table_is_a_drop_held_or_not():
    # the gripper closes on an edge of o0 at 28-30 (never "held") and launches it: it flies off
    # the table from step 31 and lies on the floor from 36 (the cream cheese of task 1)
    sp = spec()
    n, t = 80, np.arange(80)
    k = np.clip(t - 30, 0, 5)
    pos = np.stack([0.5 + 0.4 * k, np.full(n, 0.5), 0.9 - 0.18 * k], axis=1)
    res = detect(world(sp, n, pos={"o0": pos}, touch=np.where((t >= 28) & (t <= 30), "o0", "")))
    drops = [e for e in res["events"] if e["kind"] == "drop"]
    assert len(drops) == 1 and drops[0]["off_table"] and not drops[0]["recovered"]
    assert drops[0]["t_onset"] == 30 and drops[0]["t_seen"] == 31 and drops[0]["t_confirm"] == 36
    assert res["failure"] == {"kind": "drop", "t_onset": 30, "t_confirm": 36}
    # a held object let go that falls off the table is one drop (its release), not two
    held = t < 30
    res = detect(world(sp, n, pos={"o0": pos}, grasp=np.where(held, "o0", ""), finger=np.where(held, 0.02, 0.04),
                       eef=np.tile([0.5, 0.5, 0.95], (n, 1))))
    drops = [e for e in res["events"] if e["kind"] == "drop"]
    assert len(drops) == 1 and "off_table" not in drops[0] and drops[0]["t_onset"] == 30
    # 10 cm lower (onto a shelf below) is no drop off the table; one that lands in its goal is recovered
    low = pos.copy()
    low[:, 2] = np.where(t > 30, 0.8, 0.9)
    assert not [e for e in detect(world(sp, n, pos={"o0": low}))["events"] if e["kind"] == "drop"]
    res = detect(world(sp, n, pos={"o0": pos}, sat=[t >= 36]))              # it landed in its goal
    assert all(e["recovered"] for e in res["events"] if e["kind"] == "drop") and res["failure"]["kind"] != "drop"
    # an object the goal does not place ("x") leaving the table is no drop (nothing fails by it)
    res = detect(world(sp, n, pos={"x": pos}))
    assert not [e for e in res["events"] if e["kind"] == "drop"] and res["failure"]["kind"] == "goal_drift"


def test_a_fall_close_to_the_hand_is_no_drop():
    sp = spec()
    n, t = 40, np.arange(40)
    held = t < 10
    pos = np.stack([np.zeros(n), np.zeros(n), np.where(t < 10, 1.0, 0.9)], axis=1)
    eef = pos + [0, 0, 0.02]                                               # the hand follows it down
    res = detect(world(sp, n, grasp=np.where(held, "o0", ""), finger=np.where(held, 0.02, 0.04), pos={"o0": pos},
                       eef=eef))
    assert not [e for e in res["events"] if e["kind"] == "drop"]


def test_a_wrong_grasp_starts_at_the_first_contact():
    sp = spec()
    n, t = 80, np.arange(80)
    touch = np.where((t >= 12) & (t < 60), "x", "")
    grasp = np.where((t >= 15) & (t < 60), "x", "")
    d = np.linspace(0.8, 0.5, n)                                           # progress on o0 goes on meanwhile
    res = detect(world(sp, n, dist=[np.where(t < 30, d, d[29])], grasp=grasp, touch=touch,
                       finger=np.where(grasp != "", 0.02, 0.04)))
    wrong = [e for e in res["events"] if e["kind"] == "wrong_object"]
    assert [(e["object"], e["t_onset"], e["t_confirm"], e["recovered"]) for e in wrong] == [("x", 12, 15, False)]
    assert res["failure"] == {"kind": "wrong_object", "t_onset": 12, "t_confirm": 15}
    # let go and progress resumes: recovered, reported, not the failure
    d2 = np.where(t < 30, d, np.where(t < 62, d[29], d[29] - 0.02 * (t - 61)))
    res = detect(world(sp, n, dist=[d2], grasp=grasp, touch=touch, finger=np.where(grasp != "", 0.02, 0.04)))
    wrong = [e for e in res["events"] if e["kind"] == "wrong_object"]
    assert wrong[0]["recovered"] and res["failure"]["kind"] == "timeout"
    # a target is never a wrong object, and open fingers on it hold nothing
    res = detect(world(sp, n, grasp=np.where(t >= 15, "o0", ""), finger=0.02))
    assert not [e for e in res["events"] if e["kind"] == "wrong_object"]
    res = detect(world(sp, n, grasp=grasp, finger=0.04))
    assert not [e for e in res["events"] if e["kind"] == "wrong_object"]


def test_an_unrecovered_drop_or_wrong_grasp_explains_the_stall_around_it():
    ew = _drop_world(n=120, release=70)                                    # progress stops at the release
    res = detect(ew)
    assert res["failure"]["kind"] == "drop" and res["failure"]["t_onset"] == 70
    assert [e["t_onset"] for e in res["events"] if e["kind"] == "goal_drift"] == [70]
    # carried up and held there, no progress from step 30, let go at 70: the drop is the failure
    # (it makes success impossible), the stall before it a consequence of how it was carried
    sp, n, t = spec(), 120, np.arange(120)
    held = (t >= 5) & (t < 70)
    z = np.where(t < 70, 1.0, 0.8)
    pos = np.stack([np.full(n, 0.2), np.zeros(n), z], axis=1)
    eef = pos + [0, 0, 0.01]
    eef[t >= 70, 2] = 1.3
    d = np.where(t < 30, np.linspace(0.8, 0.5, n), 0.5)
    res = detect(world(sp, n, dist=[d], grasp=np.where(held, "o0", ""), finger=np.where(held, 0.02, 0.04),
                       pos={"o0": pos}, eef=eef))
    assert [e["t_onset"] for e in res["events"] if e["kind"] == "goal_drift"] == [30]
    assert res["failure"]["kind"] == "drop" and res["failure"]["t_onset"] == 70


def test_an_aborted_episode_without_an_unrecovered_event_is_censored():
    ew = world(spec(), 10, dist=[np.linspace(0.6, 0.3, 10)])
    assert detect(ew, aborted=True)["failure"] is None                     # flaw 5: no tau from the monitor
    ew = world(spec(), 40)                                                 # nothing improved for 39 steps
    assert detect(ew, aborted=True)["failure"] == {"kind": "goal_drift", "t_onset": 0, "t_confirm": W}


def test_unknown_detector_parameter_is_refused():
    with pytest.raises(ValueError, match=r"labels.detectors.windw is not a detector parameter"):
        DetectorParams.from_config({"windw": 3})


# ---------------------------------------------------------------------------------------------
# real LIBERO scenes, scripted actions; the world rows the rollout records
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    from earlywarn.collect.env import LiberoEnv
    env = LiberoEnv(tiny_config(), task_id=0, render=False)
    yield env
    env.close()


class Run:
    """One scripted episode whose world rows the rollout's reader records after every step."""

    def __init__(self, env, reset_id=0):
        self.env = env
        env.reset(reset_id, seed=7)
        self.rows = []
        self.s = Scripted(env, self.on_step)

    def on_step(self, t):
        self.rows.append(self.env.world_state())

    def result(self, success=False):
        self.ew = EpisodeWorld(pd.DataFrame(self.rows), self.env.world_spec())
        return detect(self.ew, success)

    def held(self, obj):
        return self.ew.held(obj, P)


@pytest.mark.libero
def test_the_world_spec_comes_from_the_bddl_goal(scene):
    sp = scene.world_spec()
    assert sp["targets"] == ["alphabet_soup_1", "tomato_sauce_1"]
    assert [(t["kind"], t["object"], t["dest"]) for t in sp["terms"]] == [
        ("in", "alphabet_soup_1", "basket_1_contain_region"), ("in", "tomato_sauce_1", "basket_1_contain_region")]
    pos = scene.object_positions()
    assert set(pos) == set(scene.task.objects) == set(sp["objects"])       # real bodies, no *_to_robot0_eef_pos keys
    row = scene.world_state()
    assert np.isclose(row["g0_reach"], np.linalg.norm(pos["alphabet_soup_1"] - scene.eef_pos()))


@pytest.mark.libero
def test_grasping_the_wrong_object_is_a_wrong_object_from_its_first_contact(scene):
    r = Run(scene)
    r.s.grasp("cream_cheese_1")
    res = r.result()
    held = r.held("cream_cheese_1")
    first = int(np.argmax(held))
    wrong = [e for e in res["events"] if e["kind"] == "wrong_object"]
    assert [(e["object"], e["t_confirm"]) for e in wrong] == [("cream_cheese_1", first)]
    assert wrong[0]["t_onset"] <= first and "cream_cheese_1" in r.ew.touch[wrong[0]["t_onset"]]
    assert wrong[0]["t_onset"] == 0 or "cream_cheese_1" not in r.ew.touch[wrong[0]["t_onset"] - 1]
    assert not wrong[0]["recovered"] and res["failure"]["kind"] == "wrong_object"
    assert "cream_cheese_1" in scene.grasped()          # still held after the lift


@pytest.mark.libero
def test_lift_and_release_high_is_a_drop_from_the_release(scene):
    r = Run(scene)
    r.s.grasp("alphabet_soup_1", lift=0.25)
    assert "alphabet_soup_1" in scene.grasped()
    r.s.hold(25, gripper=-1.0)
    res = r.result()
    held = np.flatnonzero(r.held("alphabet_soup_1"))
    drops = [e for e in res["events"] if e["kind"] == "drop"]
    assert [(e["object"], e["t_onset"]) for e in drops] == [("alphabet_soup_1", held[-1] + 1)]
    assert drops[0]["t_onset"] < drops[0]["t_seen"] <= drops[0]["t_onset"] + 5 <= drops[0]["t_confirm"] + 5
    assert not [e for e in res["events"] if e["kind"] == "wrong_object"]
    assert res["failure"]["kind"] == "drop" and res["failure"]["t_onset"] == held[-1] + 1


@pytest.mark.libero
def test_hovering_from_the_start_is_a_stall_from_step_0(scene):
    r = Run(scene)
    r.s.hold(W + 5, gripper=-1.0)
    res = r.result()
    assert res["failure"] == {"kind": "goal_drift", "t_onset": 0, "t_confirm": W}
    assert not progress_steps(r.ew, P).any()


@pytest.mark.libero
def test_sensible_motion_is_progress_with_no_event(scene):
    r = Run(scene)
    r.s.grasp("alphabet_soup_1", lift=0.10)             # approach, grasp and lift the target
    assert "alphabet_soup_1" in scene.grasped()
    goal = scene.destination("basket_1_contain_region")
    here = scene.eef_pos()
    step = (goal[:2] - here[:2]) / np.linalg.norm(goal[:2] - here[:2]) * 0.08
    r.s.goto(here + [step[0], step[1], 0.0])            # carry it 8 cm toward the basket ...
    r.s.goto(scene.eef_pos() - [0, 0, 0.095], tol=0.01)  # ... put it back down gently ...
    r.s.hold(8, gripper=-1.0)                           # ... and let go
    res = r.result()
    assert len(r.rows) > 40
    assert not [e for e in res["events"] if e["kind"] in ("drop", "wrong_object", "goal_drift")], res["events"]
    imp = np.flatnonzero(progress_steps(r.ew, P))
    assert len(imp) >= 8 and np.diff(np.r_[0, imp]).max() < W     # no window without progress


@pytest.mark.libero
def test_holding_the_target_still_is_a_stall_from_the_last_improvement(scene):
    r = Run(scene)
    r.s.grasp("alphabet_soup_1", lift=0.10)
    t_hold = r.s.t
    r.s.hold(W + 6, gripper=1.0)                        # holds the can still, going nowhere
    res = r.result()
    first_held = int(np.argmax(r.held("alphabet_soup_1")))
    assert res["failure"]["kind"] == "goal_drift", res["events"]
    assert first_held - 15 <= res["failure"]["t_onset"] <= t_hold          # lifting it straight up is no progress
    assert res["failure"]["t_confirm"] == res["failure"]["t_onset"] + W
    assert not [e for e in res["events"] if e["kind"] == "drop"]


@pytest.fixture(scope="module")
def mugs():
    from earlywarn.collect.env import LiberoEnv
    env = LiberoEnv(tiny_config(tasks=(4,)), task_id=4, render=False)
    yield env
    env.close()


def _expert(env, reset_id, **kw):
    from helpers_rollout import expert_run

    rows = []
    ex = expert_run(env, reset_id, on_step=lambda t: rows.append(env.world_state()), **kw)
    return EpisodeWorld(pd.DataFrame(rows), env.world_spec()), ex


@pytest.mark.libero
@pytest.mark.parametrize("reset_id", [0, 1, 2])
def test_a_mug_released_above_its_plate_is_placed_not_dropped(mugs, reset_id):
    """The expert lets each mug go 10 cm above its plate: it falls (> 6 cm, > 12 cm from the
    hand: the study's drop criteria) and lands on the plate. No drop, unless it ends off its
    plate (benchmarks/detectors.py runs 20 init states)."""
    ew, _ = _expert(mugs, reset_id, release_above=0.10)
    res = detect(ew, success=bool(ew.sat[:, -1].all()))
    falls = [t for t in range(1, ew.n) for m in ew.targets if ew.held(m, P)[t - 1] and not ew.held(m, P)[t]]
    assert falls, "no mug was released"
    for ev in (e for e in res["events"] if e["kind"] == "drop"):
        assert not ew.placed(ev["object"])[-1], ev        # a drop that ended placed is false
    placed = [m for m in ew.targets if ew.placed(m)[-1]]
    assert placed, "neither mug landed on its plate"
    assert not [e for e in res["events"] if e["kind"] == "drop" and e["object"] in placed]


@pytest.mark.libero
def test_a_mug_let_go_high_over_the_table_is_a_drop_from_its_release(mugs):
    rows = []
    from helpers_rollout import expert_run
    expert_run(mugs, 0, on_step=lambda t: rows.append(mugs.world_state()), until=lambda ex: ex.phase == "PickPlace:carry")
    s = Scripted(mugs, gripper=1.0, on_step=lambda t: rows.append(mugs.world_state()))
    s.goto(mugs.eef_pos() + [0, 0, 0.15])               # up, away from both plates
    t_open = len(rows)
    s.hold(P.settle_steps + 10, gripper=-1.0)           # open: it falls to the table
    ew = EpisodeWorld(pd.DataFrame(rows), mugs.world_spec())
    mug = next(m for m in ew.targets if ew.held(m, P)[t_open - 1])
    left = int(np.flatnonzero(ew.held(mug, P))[-1]) + 1   # first step out of the hand
    res = detect(ew)
    drops = [e for e in res["events"] if e["kind"] == "drop"]
    assert [(e["object"], e["t_onset"]) for e in drops] == [(mug, left)]
    assert t_open <= left <= drops[0]["t_seen"] <= left + 5, (t_open, left, drops)
    assert res["failure"] == {"kind": "drop", "t_onset": left, "t_confirm": drops[0]["t_confirm"]}


def _default_tasks():
    from earlywarn.config import load_config
    return load_config()["env"]["tasks"]


@pytest.mark.libero
@pytest.mark.parametrize("task", _default_tasks())
def test_the_experts_own_episodes_succeed_with_no_failure_event(task):
    """On every task of the default study the expert's grasps, carries and placements (init
    state 0) raise no wrong_object and no unrecovered drop, and its success ends the last
    pause: the detectors give a successful episode no failure."""
    from earlywarn.collect.env import LiberoEnv
    env = LiberoEnv(tiny_config(tasks=(task,)), task_id=task, render=False)
    try:
        ew, _ = _expert(env, 0)
    finally:
        env.close()
    assert ew.sat[:, -1].all(), "the expert failed"
    res = detect(ew, success=True)
    assert res["failure"] is None
    assert not [e for e in res["events"] if e["kind"] == "wrong_object"], res["events"]
    assert not [e for e in res["events"] if e["kind"] == "drop" and not e["recovered"]], res["events"]
    assert not [e for e in res["events"] if e["kind"] == "goal_drift"]
    print(f"\ntask {task}: {ew.n} steps, pauses {[(e['t_onset'], e['t_end']) for e in res['events'] if e['kind'] == 'pause']}")
