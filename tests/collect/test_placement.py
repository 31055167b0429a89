"""Fresh placements vs the benchmark's init states (issue 13): the distance rule on known
geometry, and in real LIBERO that a fresh draw is a function of its seed and is no benchmark
scene."""
import numpy as np
import pytest

from earlywarn.collect.placement import (PlacementError, benchmark_spacing, check_fresh,
                                         nearest_benchmark, qpos_part)

NQ = 3


def _states(q):
    """Flattened states [time, qpos (3), qvel (2)] around the given qpos rows."""
    q = np.atleast_2d(np.asarray(q, float))
    return np.hstack([np.full((len(q), 1), 7.0), q, np.full((len(q), 2), 0.5)])


BENCH = _states([[0, 0, 0], [1, 0, 0], [0, 3, 0], [0, 0, 5]])


def test_spacing_is_the_smallest_pairwise_qpos_distance():
    assert benchmark_spacing(BENCH, NQ) == pytest.approx(1.0)
    # time and velocities are not part of the scene: changing them changes nothing
    other = BENCH.copy()
    other[:, 0] = [0, 1, 2, 3]
    other[:, -2:] = 9
    assert benchmark_spacing(other, NQ) == pytest.approx(1.0)
    assert qpos_part(BENCH, NQ).shape == (4, 3)


def test_nearest_and_the_check():
    i, d = nearest_benchmark(_states([0, 2.9, 0.1])[0], BENCH, NQ)
    assert i == 2 and d == pytest.approx(np.hypot(0.1, 0.1))
    far = _states([3, 3, 3])[0]
    out = check_fresh(far, BENCH, NQ)
    assert out["nearest"] == 2 and out["distance"] > out["spacing"] == pytest.approx(1.0)
    with pytest.raises(PlacementError, match="benchmark init state 3"):
        check_fresh(BENCH[3], BENCH, NQ, where="demos")            # a benchmark state itself
    with pytest.raises(PlacementError, match="demos: task 4: .* init state 1, not farther than"):
        check_fresh(_states([1.5, 0, 0])[0], BENCH, NQ, where="demos: task 4")   # 0.5 < spacing 1
    with pytest.raises(PlacementError, match="not farther"):
        check_fresh(_states([2.0, 0, 0])[0], BENCH, NQ)            # exactly the spacing: refused
    with pytest.raises(PlacementError, match="fewer than"):
        qpos_part(np.zeros(3), NQ)


@pytest.mark.libero
def test_fresh_draws_are_seeded_and_are_no_benchmark_scene():
    """Task 4 in real LIBERO: placement seed s gives the same scene every time it is drawn,
    another seed another scene; each drawn scene is farther from every benchmark init state
    than the benchmark states are from each other; a benchmark reset starts from its state."""
    from earlywarn.collect.env import LiberoEnv
    from earlywarn.config import load_config

    cfg = load_config(None)
    with LiberoEnv(cfg, 4, render=False, placement="fresh") as env:
        env.reset(1000, 7, warmup=False)
        a = env.placement_state.copy()
        env.reset(1001, 7, warmup=False)
        b = env.placement_state.copy()
        env.reset(1000, 8, warmup=False)           # the collection seed does not move the scene
        c = env.placement_state.copy()
        np.testing.assert_array_equal(qpos_part(a, env.nq), qpos_part(c, env.nq))
        assert np.linalg.norm(qpos_part(a, env.nq) - qpos_part(b, env.nq)) > 1e-3
        for s in (a, b):
            check_fresh(s, env.init_states, env.nq)
        np.testing.assert_array_equal(env.inner.sim.get_state().flatten()[1:1 + env.nq], qpos_part(c, env.nq)[0])
    with LiberoEnv(cfg, 4, render=False) as env:
        env.reset(3, 7, warmup=False)
        np.testing.assert_array_equal(env.placement_state, env.init_states[3])
        with pytest.raises(PlacementError):
            check_fresh(env.placement_state, env.init_states, env.nq)


@pytest.mark.libero
def test_a_fresh_collection_rolls_out_on_its_placement_seeds(tmp_path):
    """A collection with ``placement: fresh`` through the rollout job: its resets are placement
    seeds (2000 is no benchmark init state), the shard's manifest says so, and its two episodes
    start from different scenes; the same collection as benchmark would refuse reset 2000."""
    import json

    from helpers_rollout import tiny_config, tiny_policy

    from earlywarn.collect.env import EnvError, LiberoEnv
    from earlywarn.collect.job import run_shard, shard_config, shard_spec
    from earlywarn.config import load_config
    from earlywarn.traces import shard as trace

    over = {"collections": {"fresh": {"seed": 10, "resets": [2000, 2002], "placement": "fresh", "shifts": ["clean"]}},
            "protocols": {"matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"}}}
    cfg = tiny_config(max_steps=4, over=over)
    spec = json.loads(shard_spec(cfg, "clean", 0, 10, tmp_path / "out", tmp_path / "partial"))
    assert spec["config"]["env"]["placement"] == "fresh" and spec["resets"] == [2000, 2001]
    assert "placement" not in shard_config(cfg, "clean", 7)["env"]    # benchmark shards unchanged
    out = run_shard(load_config(spec["config"]), "clean", 0, 10, spec["resets"], tmp_path / "out", tmp_path / "p",
                    policy=tiny_policy(0), progress=False)
    sh = trace.read_shard(out, verify=True)
    assert sh.manifest["config"]["env"]["placement"] == "fresh"
    assert list(sh.episodes["reset_id"]) == [2000, 2001]
    a, b = sh.frames([0, int(sh.episodes["n_steps"].iloc[0])])     # each episode's first image
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 1.0
    with LiberoEnv(spec["config"], 0, render=False, placement="benchmark") as env:
        with pytest.raises(EnvError, match="reset 2000 is out of range"):
            env.reset(2000, 10)
