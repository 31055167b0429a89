"""Scripted expert: its geometry (pure), its skills in real LIBERO (physics only) and noisy demo
recording (rendered)."""
from types import SimpleNamespace

import numpy as np
import pytest

from earlywarn.config import load_config
from earlywarn.training.expert import (TASK_PLANS, YAW_RANGE, PickPlace, ScriptedExpert, TurnKnob, box_sdf,
                                       clearance, closing_yaw, eef_frame, geom_points, gripper_boxes,
                                       make_physics_env, rotvec_from_mat, rotz, run_expert_episode,
                                       yaw_for_closing_axis)

TASK = 4          # the mug task: the gripper-label and demo tests use it


# --- geometry (no simulator) ---------------------------------------------------------------
def test_geometry_helpers():
    R = rotz(0.7)
    assert np.allclose(rotvec_from_mat(R), [0, 0, 0.7])
    assert np.allclose(rotvec_from_mat(np.eye(3)), 0)
    # yaw is chosen mod pi nearest the reference
    assert np.isclose(yaw_for_closing_axis(-np.pi / 2, np.pi / 2), np.pi / 2)
    assert np.isclose(yaw_for_closing_axis(0.1, np.pi / 2), 0.1)


def test_closing_yaw_never_turns_the_wrist_by_pi():
    # closing along world x: yaw 0 or pi. From yaw ~pi the wrist stays there (a ~pi turn has an
    # ill-defined axis and tilted the gripper); yaw 0 is outside the wrist's range anyway
    assert np.isclose(closing_yaw(0.0, current=3.1), np.pi)
    assert np.isclose(closing_yaw(np.pi, current=-3.1), np.pi)
    assert np.isclose(closing_yaw(0.0, current=np.pi / 2), np.pi)
    # closing along y from the start pose: stay at pi/2
    assert np.isclose(closing_yaw(-np.pi / 2, current=np.pi / 2), np.pi / 2)
    for a in np.linspace(-np.pi, np.pi, 25):
        for cur in np.linspace(-np.pi, np.pi, 9):
            y = closing_yaw(a, cur)
            assert YAW_RANGE[0] <= y <= YAW_RANGE[1]
            assert np.isclose(np.cos(2 * (y - a)), 1.0)        # closes along a (mod pi)


def test_box_sdf_and_gripper_sweep():
    box = np.array([[[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]])
    q = np.array([[0, 0, 0], [2, 0, 0], [0, 0, -3], [2, 2, 0], [0.5, 0, 0]], float)
    assert np.allclose(box_sdf(q, box), [-1, 1, 2, np.sqrt(2), -0.5])
    # eef frame, -z is up: a point 2.5 cm above the hand is clear of the gripper at its pose
    # but inside the volume swept by descending from 10 cm above
    above_hand = np.array([[0.09, 0.0, -0.15]])
    assert np.isclose(box_sdf(above_hand, gripper_boxes(sweep=0.0))[0], 0.025)
    assert box_sdf(above_hand, gripper_boxes(sweep=0.10))[0] < 0
    # between the open fingers at pad height: 3 cm below the hand, 3.9 cm from each finger
    assert np.isclose(box_sdf(np.zeros((1, 3)), gripper_boxes())[0], 0.03)
    # clearance in world coordinates: an obstacle 1 cm beside the outer face of a finger
    R = eef_frame(0.0)                            # fingers close along world x
    P = np.array([[0.039 + 0.026 + 0.01, 0.0, 0.5]])
    assert np.isclose(clearance(P, np.array([0.0, 0.0, 0.5]), R, gripper_boxes()), 0.01, atol=1e-6)


def test_geom_points_lie_on_the_geom_surface():
    model = SimpleNamespace(geom_type=np.array([6, 5]), geom_size=np.array([[0.02, 0.03, 0.01], [0.04, 0.05, 0]]))
    box = geom_points(model, 0, spacing=0.01)
    assert np.allclose(np.abs(box / [0.02, 0.03, 0.01]).max(1), 1.0)
    assert (np.ptp(box, 0) > [0.039, 0.059, 0.019]).all()
    cyl = geom_points(model, 1, spacing=0.01)
    r = np.linalg.norm(cyl[:, :2], axis=1)
    on_side = np.isclose(r, 0.04)
    on_cap = np.isclose(np.abs(cyl[:, 2]), 0.05)
    assert (on_side | on_cap).all() and on_side.sum() > 50


def test_unknown_task_is_one_line_error():
    with pytest.raises(ValueError, match="no scripted plan for libero_10 task 8"):
        ScriptedExpert(None, 8)
    assert sorted(TASK_PLANS) == [0, 1, 2, 3, 4, 6, 7]
    with pytest.raises(ValueError, match="release must be 'drop' or 'lower', got 'fling'"):
        PickPlace("a", ["in", "a", "b"], "b", release="fling")


# --- real LIBERO ---------------------------------------------------------------------------
def _expert_at(env, inits, task, init):
    env.seed(0)
    env.reset()
    env.set_init_state(inits[init])
    for _ in range(10):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    return ScriptedExpert(env.env, task)


@pytest.mark.libero
def test_box_grasp_slides_away_from_a_neighbour():
    """Task 1, init state 0: the cream cheese box lies 3 cm from the milk carton. Grasped at
    its middle, an open finger lands on the carton (the old expert's failure); the chosen
    grasp slides along the box's long side until the fingers clear it."""
    env, inits, _ = make_physics_env(1)
    try:
        ex = _expert_at(env, inits, 1, 0)
        skill = TASK_PLANS[1][0]
        cands = skill._score_grasps(ex)
        box, _ = ex.obj_pose("cream_cheese_1")
        centre = min(cands, key=lambda g: np.linalg.norm(g.pos[:2] - box[:2]))
        best = skill.choose_grasp(ex)
        assert centre.clear < 0 < best.clear
        milk, _ = ex.obj_pose("milk_1")
        assert np.linalg.norm(best.pos[:2] - milk[:2]) > np.linalg.norm(centre.pos[:2] - milk[:2]) + 0.005
    finally:
        env.close()


@pytest.mark.libero
def test_knob_fingers_close_across_the_fin():
    """Task 2: the knob's fin is 2.5 cm thick and 9 cm long; the fingers (7.8 cm apart when
    open) must close across its thickness, i.e. perpendicular to its long side."""
    env, inits, _ = make_physics_env(2)
    try:
        ex = _expert_at(env, inits, 2, 0)
        knob = next(s for s in TASK_PLANS[2] if isinstance(s, TurnKnob))
        grasp, angle, fin, _ = knob.knob(ex)
        P = ex.scene.geom_points(ex.sim, fin)[:, :2] - grasp[:2]
        u = np.array([np.cos(angle), np.sin(angle)])
        across, along = P @ u, P @ np.array([-u[1], u[0]])
        assert np.ptp(across) < 0.03 and np.ptp(along) > 0.07
    finally:
        env.close()


# every task with a plan (the candidates of the default study, docs/policy.md): two benchmark init
# states and one fresh placement (LIBERO's own sampler, env.seed(s); env.reset(), as the demos
# are recorded; seeds >= 1000, never a collection seed) in one env, as benchmarks/expert_success.py
# runs them. A task whose expert regresses on any of the three fails here (benchmarks/results/
# expert.md: 49/50 or 50/50 init states and 20/20 fresh seeds 1000-1019 of tasks 0-4; task 6
# 46/50 and 18/20, task 7 50/50 and 20/20, its cases among the successes).
SOLVE_CASES = {0: ((11, 37), 1013), 1: ((12, 41), 1011), 2: ((7, 33), 1002), 3: ((1, 29), 1000),
               4: ((19, 44), 1017), 6: ((2, 33), 1001),
               7: ((3, 8), 1002)}


@pytest.mark.libero
@pytest.mark.parametrize("task", sorted(TASK_PLANS))
def test_expert_solves_init_states_and_a_fresh_placement(task):
    inits_used, seed = SOLVE_CASES[task]
    env, inits, _ = make_physics_env(task)
    results = []
    try:
        for init in inits_used:
            results.append(("init", init, run_expert_episode(env, inits[init], task, max_steps=520)))
        results.append(("fresh", seed, run_expert_episode(env, None, task, max_steps=520, seed=seed)))
    finally:
        env.close()
    for kind, i, r in results:
        assert r["success"] and all(r["goals"].values()), (task, kind, i, r)


@pytest.fixture(scope="module")
def physics_env():
    env, inits, lang = make_physics_env(TASK)
    yield env, inits
    env.close()


@pytest.mark.libero
@pytest.mark.parametrize("init", [0, 2])
def test_noisy_expert_gripper_labels_do_not_chatter(physics_env, init):
    """Two mugs, one grasp and one release each: the gripper label changes exactly 4 times
    (close, open, close, open). Before the rim-grasp fix it blipped open for a step right
    after each grasp and closed for a step during each release, and the cloned policy
    learned to chatter its gripper."""
    env, inits = physics_env
    grip = []
    r = run_expert_episode(env, inits[init], TASK, max_steps=400, noise=0.05, seed=11,
                           on_step=lambda t, obs, label, executed: grip.append(label[6]))
    assert r["success"] and r["steps"] < 400, r
    changes = np.flatnonzero(np.diff(np.asarray(grip)) != 0)
    assert len(changes) == 4, changes
    assert grip[0] == -1.0 and grip[-1] == -1.0


@pytest.mark.libero
def test_expert_does_not_succeed_without_acting(physics_env):
    # the success check is real: holding still for the same budget does not solve the task
    env, inits = physics_env
    env.seed(0)
    env.reset()
    env.set_init_state(inits[0])
    for _ in range(30):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert not env.check_success()


@pytest.mark.libero
def test_demo_recording_is_seeded_and_labels_stay_clean():
    from earlywarn.training.demos import record_episode
    from earlywarn.collect.env import LiberoEnv

    cfg = load_config(overrides={"env": {"camera_size": 64}})
    with LiberoEnv(cfg, TASK) as env:
        a = record_episode(env, TASK, 0, seed=3, noise=0.2, image_size=32, max_steps=12)
        b = record_episode(env, TASK, 0, seed=3, noise=0.2, image_size=32, max_steps=12)
        c = record_episode(env, TASK, 0, seed=4, noise=0.2, image_size=32, max_steps=12)
    assert a["images"].shape == (12, 32, 32, 3) and a["images"].dtype == np.uint8
    assert np.array_equal(a["images"], b["images"]) and np.array_equal(a["executed"], b["executed"])
    assert not np.array_equal(a["executed"], c["executed"])
    # noise only on the arm dims; the gripper and the labels are the expert's
    assert np.array_equal(a["executed"][:, 6], a["actions"][:, 6])
    assert not np.allclose(a["executed"][:, :6], a["actions"][:, :6])
    assert np.abs(a["executed"]).max() <= 1.0


def test_dip_window_is_seeded_and_inside_its_ranges():
    from earlywarn.training.demos import dip_window

    assert dip_window(None, 11, 0, 1000) == (0, 0)
    assert dip_window({"fraction": 0.0, "start": [8, 30], "length": [6, 14]}, 11, 0, 1000) == (0, 0)
    dip = {"fraction": 1.0, "start": [8, 30], "length": [6, 14]}
    wins = [dip_window(dip, 11, 0, r) for r in range(1000, 1200)]
    assert all(8 <= a <= 30 and 6 <= b - a <= 14 for a, b in wins)
    assert wins == [dip_window(dip, 11, 0, r) for r in range(1000, 1200)]          # seeded
    assert len(set(wins)) > 20 and wins != [dip_window(dip, 12, 0, r) for r in range(1000, 1200)]
    half = sum(dip_window(dict(dip, fraction=0.5), 11, 0, r) != (0, 0) for r in range(1000, 1400))
    assert 160 < half < 240                                                         # ~ binomial(400, 0.5)
    for bad in (dict(dip, start=[5, 3]), dict(dip, fraction=0.01, length=[4, 2])):   # refused, dipped or not
        with pytest.raises(ValueError, match="demos.dip"):
            dip_window(bad, 11, 0, 1000)


def test_task_placements_replace_the_placement_range_of_their_task_only():
    from earlywarn.training.demos import demo_resets

    d = {"placement": "fresh", "placements": [1000, 1050], "resets": [0, 50], "stride": 1,
         "task_placements": {"0": [1000, 1100]}}
    assert demo_resets(d, 0) == list(range(1000, 1100))
    assert demo_resets(d, 4) == list(range(1000, 1050))
    assert demo_resets(dict(d, task_placements={0: [1200, 1210]}, stride=3), 0) == [1200, 1203, 1206, 1209]
    assert demo_resets(dict(d, task_placements=None), 0) == list(range(1000, 1050))
    assert demo_resets(dict(d, placement="benchmark"), 0) == list(range(0, 50))     # init states: no override


@pytest.mark.libero
def test_demo_dip_executes_a_plain_descent_and_keeps_the_expert_labels():
    from earlywarn.training.demos import DIP_ACTION, record_episode
    from earlywarn.collect.env import LiberoEnv

    cfg = load_config(overrides={"env": {"camera_size": 64}})
    dip = {"fraction": 1.0, "start": [2, 2], "length": [4, 4]}
    with LiberoEnv(cfg, TASK) as env:
        a = record_episode(env, TASK, 0, seed=3, noise=0.05, image_size=32, max_steps=10, dip=dip)
        b = record_episode(env, TASK, 0, seed=3, noise=0.05, image_size=32, max_steps=10)
    assert a["dip"].tolist() == [False] * 2 + [True] * 4 + [False] * 4 and not b["dip"].any()
    assert np.array_equal(a["executed"][2:6, :6], np.tile(DIP_ACTION, (4, 1)).astype(np.float32))
    assert np.array_equal(a["executed"][2:6, 6], a["actions"][2:6, 6])
    # before the dip the two episodes are the same; after it the hand is lower than without it
    assert np.array_equal(a["executed"][:2], b["executed"][:2])
    assert a["proprio"][6, 2] < b["proprio"][6, 2] - 0.01                         # 4 steps: about 2 cm
