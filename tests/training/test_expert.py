"""Scripted expert in real LIBERO (physics only) and noisy demo recording (rendered)."""
import numpy as np
import pytest

from earlywarn.config import load_config
from earlywarn.training.expert import (TASK_PLANS, ScriptedExpert, make_physics_env, rotvec_from_mat, rotz,
                              run_expert_episode, yaw_for_closing_axis)

TASK = 4          # the mug task: the expert's most reliable plan (see docs/policy.md)


def test_geometry_helpers():
    R = rotz(0.7)
    assert np.allclose(rotvec_from_mat(R), [0, 0, 0.7])
    assert np.allclose(rotvec_from_mat(np.eye(3)), 0)
    # yaw is chosen mod pi nearest the reference
    assert np.isclose(yaw_for_closing_axis(-np.pi / 2, np.pi / 2), np.pi / 2)
    assert np.isclose(yaw_for_closing_axis(0.1, np.pi / 2), 0.1)


def test_unknown_task_is_one_line_error():
    with pytest.raises(ValueError, match="no scripted plan for libero_10 task 7"):
        ScriptedExpert(None, 7)
    assert sorted(TASK_PLANS) == [0, 1, 2, 3, 4]


@pytest.fixture(scope="module")
def physics_env():
    env, inits, lang = make_physics_env(TASK)
    yield env, inits
    env.close()


@pytest.mark.parametrize("init", [0, 1])
def test_expert_succeeds_in_real_libero(physics_env, init):
    env, inits = physics_env
    r = run_expert_episode(env, inits[init], TASK, max_steps=400)
    assert r["success"], r
    assert r["steps"] < 400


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
    assert r["success"], r
    changes = np.flatnonzero(np.diff(np.asarray(grip)) != 0)
    assert len(changes) == 4, changes
    assert grip[0] == -1.0 and grip[-1] == -1.0


def test_expert_does_not_succeed_without_acting(physics_env):
    # the success check is real: holding still for the same budget does not solve the task
    env, inits = physics_env
    env.seed(0)
    env.reset()
    env.set_init_state(inits[0])
    for _ in range(30):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert not env.check_success()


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
