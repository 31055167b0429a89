"""Task progress from LIBERO's goal (``collect/progress.py``), on real LIBERO-10 scenes.

One test per predicate kind, each driving a real scene so that the predicate becomes true and
checking that its own goal term carried the progress there: its distance falls most of the way
before LIBERO's check flips, and the label stage's ratchet (``analysis/detectors.py``) counts
improvements of exactly that term on the way. Each test also runs the same check with the
term's distance held constant (the term removed) and asserts that it fails, so the test cannot
pass without the term. The scripted expert (physics only) turns the stove knob and puts the moka
pot on the stove (task 2), puts the bowl in the drawer and closes it (task 3), puts the soup in
the basket (task 0) and the mug on its plate (task 4); the joint kinds nobody's goal uses the
other way round (open, turn off) and the microwave door (task 9) are moved joint by joint.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from helpers_rollout import expert_run, tiny_config

from earlywarn.analysis.detectors import DetectorParams, EpisodeWorld, progress_detail

P = DetectorParams()
pytestmark = pytest.mark.libero


def _env(task):
    from earlywarn.collect.env import LiberoEnv
    return LiberoEnv(tiny_config(tasks=(task,)), task_id=task, render=False)


def drives(ew: EpisodeWorld, j: int) -> tuple[bool, str]:
    """Whether goal term ``j`` carried the episode to its predicate: LIBERO's check holds at the
    end; before it first holds, the term's distance fell to at most half its largest value (a
    placement's distance is body to region site, which keeps the height between them) and the
    ratchet counted at least 3 improvements of that distance."""
    sat = ew.sat[j]
    if not sat[-1]:
        return False, "the predicate never held"
    t_sat = int(np.argmax(sat))
    d = ew.dist[j, :t_sat]
    if not len(d) or d.max() <= 0:
        return False, "no distance before the predicate held"
    _, gains = progress_detail(ew, P)
    n_gain = int(gains[:t_sat, j, 0].sum())
    ok = d[-1] <= d.max() / 2 and n_gain >= 3
    return ok, f"distance {d.max():.3f} -> {d[-1]:.3f} before step {t_sat}, {n_gain} improvements of it"


def removed(ew: EpisodeWorld, j: int) -> EpisodeWorld:
    """``ew`` with term ``j``'s distance constant (the term removed from progress)."""
    out = EpisodeWorld.__new__(EpisodeWorld)
    out.__dict__.update(ew.__dict__)
    out.dist = ew.dist.copy()
    out.dist[j] = ew.dist[j, 0]
    return out


def check(ew: EpisodeWorld, kind: str):
    js = [j for j, t in enumerate(ew.terms) if t["kind"] == kind]
    assert js, f"no {kind} term in {[t['pred'] for t in ew.terms]}"
    for j in js:
        ok, why = drives(ew, j)
        assert ok, f"{ew.terms[j]['pred']}: {why}"
        assert not drives(removed(ew, j), j)[0], f"{ew.terms[j]['pred']}: passes without its term"


@pytest.fixture(scope="module")
def expert_worlds():
    """The expert's world rows on init state 0 of tasks 2, 3, 0, 4 (what a rollout records)."""
    out = {}
    for task in (2, 3, 0, 4):
        env = _env(task)
        try:
            rows = []
            expert_run(env, 0, on_step=lambda t: rows.append(env.world_state()))
            out[task] = EpisodeWorld(pd.DataFrame(rows), env.world_spec())
        finally:
            env.close()
    return out


def test_a_knob_turned_on_task_2(expert_worlds):
    ew = expert_worlds[2]
    assert ew.terms[0]["unit"] == "rad" and ew.terms[0]["threshold"] == 0.5
    check(ew, "turnon")


def test_an_object_put_on_a_region_task_2(expert_worlds):
    assert expert_worlds[2].terms[1]["dest"] == "flat_stove_1_cook_region"
    check(expert_worlds[2], "on")


def test_a_drawer_closed_task_3(expert_worlds):
    ew = expert_worlds[3]
    assert ew.terms[0]["unit"] == "m" and ew.terms[0]["joints"] == ["white_cabinet_1_bottom_level"]
    check(ew, "close")


def test_an_object_put_in_a_drawer_task_3(expert_worlds):
    check(expert_worlds[3], "in")


def test_an_object_put_in_a_basket_task_0(expert_worlds):
    ew = expert_worlds[0]
    check(ew, "in")
    assert len([t for t in ew.terms if t["kind"] == "in"]) == 2


def test_an_object_put_on_an_object_task_4(expert_worlds):
    ew = expert_worlds[4]
    assert [t["dest"] for t in ew.terms] == ["plate_1", "plate_2"]
    check(ew, "on")


def _joint_path(env, pred, joint, q0, q1, n=24):
    """Move ``joint`` from q0 to q1 in ``n`` steps (setting the joint, then mj_forward) and
    record the world rows of a spec with the one predicate ``pred``."""
    from earlywarn.collect.progress import WorldReader, goal_spec

    env.reset(0, seed=7)
    sp = goal_spec(env, goal=[pred])
    reader = WorldReader(env, sp)
    sim = env.inner.sim
    addr = sim.model.get_joint_qpos_addr(joint)
    rows = []
    for q in np.linspace(q0, q1, n):
        sim.data.qpos[addr] = q
        sim.forward()
        rows.append(reader.read())
    return EpisodeWorld(pd.DataFrame(rows), sp)


def test_drawer_opened_and_closed_joint_by_joint():
    env = _env(3)
    try:
        region, joint = "white_cabinet_1_bottom_region", "white_cabinet_1_bottom_level"
        check(_joint_path(env, ["open", region], joint, 0.005, -0.155), "open")
        check(_joint_path(env, ["close", region], joint, -0.155, 0.004), "close")
    finally:
        env.close()


def test_stove_turned_on_and_off_joint_by_joint():
    env = _env(2)
    try:
        check(_joint_path(env, ["turnon", "flat_stove_1"], "flat_stove_1_button", 0.0, 0.7), "turnon")
        check(_joint_path(env, ["turnoff", "flat_stove_1"], "flat_stove_1_button", 0.7, -0.004), "turnoff")
    finally:
        env.close()


def test_microwave_door_opened_and_closed_joint_by_joint():
    env = _env(9)
    try:
        check(_joint_path(env, ["open", "microwave_1"], "microwave_1_microjoint", -0.002, -1.6), "open")
        check(_joint_path(env, ["close", "microwave_1"], "microwave_1_microjoint", -1.6, -0.002), "close")
    finally:
        env.close()


def test_every_libero_10_goal_has_a_term_per_predicate():
    """goal_spec covers all ten tasks' goals; a predicate kind without a term is refused."""
    from earlywarn.collect.progress import GoalError, goal_spec

    for task in range(10):
        env = _env(task)
        try:
            sp = goal_spec(env)
            assert [t["pred"] for t in sp["terms"]] == [[str(x) for x in p] for p in env.task.goal]
            row = env.world_state()
            assert all(row[f"g{t['i']}_dist"] >= 0 for t in sp["terms"])
            if task == 9:
                with pytest.raises(GoalError, match=r"goal predicate \['up', 'porcelain_mug_1'\] of task 9 has no "
                                                   r"progress term \(supported kinds: on, in, open, close, turnon, turnoff\)"):
                    goal_spec(env, goal=[["up", "porcelain_mug_1"]])
        finally:
            env.close()
