"""Episode resets that reuse the compiled model (``LiberoEnv(reuse_model=True)``, the default)
against robosuite's hard reset (``reuse_model=False``: the model regenerated and recompiled, its
meshes re-simplified, a new render context), on real LIBERO task 4: the same flattened MuJoCo
state, MjData arrays, model parameters (fixture poses, colours, simplified meshes), observations
(image and proprio), rewards and success flags, after the reset and over a fixed action
sequence, for benchmark init states and for fresh placements drawn by LIBERO's sampler (which
must draw the same scene after ``env.seed(s)``); and the hard reset's old render context is freed
before the new one is made (the robosuite context's ``__del__`` would otherwise delete the new
context's GL objects and release it whenever the cyclic GC happens to run)."""
from __future__ import annotations

import gc

import numpy as np
import pytest

from helpers_rollout import tiny_config

from earlywarn.collect.env import LiberoEnv

pytestmark = pytest.mark.libero

DATA = ("qpos", "qvel", "qacc", "qacc_warmstart", "act", "ctrl", "mocap_pos", "mocap_quat", "xpos", "xquat",
        "sensordata", "time")
MODEL = ("body_pos", "body_quat", "geom_rgba", "site_rgba", "geom_group", "mesh_vert", "mesh_face", "mesh_facenum")
STEPS = 12


def _snapshot(env, obs) -> dict:
    d, m = env.inner.sim.data._data, env.inner.sim.model._model
    out = {f"data.{k}": np.array(getattr(d, k)) for k in DATA}
    out.update({f"model.{k}": np.array(getattr(m, k)) for k in MODEL})
    out.update({f"obs.{k}": np.array(v) for k, v in obs.items()})
    out["state"] = env.sim_state()
    return out


def _record(cfg, placement, episodes, reuse):
    """Per episode: the placement state, and a snapshot after the reset and after each step of a
    fixed random action sequence (with reward and success)."""
    recs = []
    with LiberoEnv(cfg, 4, placement=placement, reuse_model=reuse) as env:
        for r, s in episodes:
            obs = env.reset(r, s)
            rec = [{"placement_state": env.placement_state.copy(), **_snapshot(env, obs)}]
            rng = np.random.default_rng(r)
            for _ in range(STEPS):
                a = np.concatenate([rng.uniform(-1, 1, 6), [rng.choice([-1.0, 1.0])]])
                obs, reward, done, _ = env.step(a)
                rec.append({"reward": np.array([reward, done], dtype=float), **_snapshot(env, obs)})
            recs.append(rec)
        counts = (env.hard_resets, env.soft_resets)
    return recs, counts


def _differences(a, b) -> list:
    return sorted({f"episode {e} step {t}: {k}" for e, (ea, eb) in enumerate(zip(a, b))
                   for t, (sa, sb) in enumerate(zip(ea, eb)) for k in sa
                   if not (np.shape(sa[k]) == np.shape(sb[k]) and np.array_equal(sa[k], sb[k]))})


@pytest.mark.parametrize("placement, episodes", [
    ("benchmark", [(0, 7), (1, 7), (0, 7)]),       # the third episode repeats the first scene
    ("fresh", [(2000, 10), (2001, 10)]),            # LIBERO's placement sampler after env.seed(s)
])
def test_reused_model_reset_equals_hard_reset(placement, episodes):
    cfg = tiny_config(tasks=(4,), over={"env": {"camera_size": 128, "num_steps_wait": 10}})
    hard, n_hard = _record(cfg, placement, episodes, reuse=False)
    soft, n_soft = _record(cfg, placement, episodes, reuse=True)
    assert n_hard == (len(episodes), 0) and n_soft == (1, len(episodes) - 1)
    assert _differences(hard, soft) == []
    # the reused model was simplified once and is not simplified again (same triangle counts)
    assert soft[-1][0]["model.mesh_facenum"].sum() == hard[0][0]["model.mesh_facenum"].sum()
    if placement == "benchmark":
        assert _differences(soft[:1], soft[2:]) == []          # same scene, same episode
        assert not np.array_equal(soft[0][0]["state"], soft[1][0]["state"])
    else:
        assert not np.array_equal(soft[0][0]["placement_state"], soft[1][0]["placement_state"])


def test_hard_reset_frees_the_old_render_context():
    """After a hard reset exactly one robosuite render context is alive (the new one): the old
    one, its sim and the frustum culler were freed while the old GL context was current. Frames
    after a forced garbage collection equal those of the same state right after a reset."""
    from robosuite.utils.binding_utils import MjRenderContext

    def alive():
        return sum(isinstance(o, MjRenderContext) for o in gc.get_objects())

    cfg = tiny_config(tasks=(4,), over={"env": {"camera_size": 128, "num_steps_wait": 2}})
    with LiberoEnv(cfg, 4, reuse_model=False) as env:
        first = env.reset(0, 7)["agentview_image"]
        assert env.render_info["culling"] == "on" and alive() == 1
        again = env.reset(0, 7)["agentview_image"]
        assert alive() == 1
        gc.collect()
        a = env.step(np.zeros(7))[0]["agentview_image"]
        env.reset(0, 7)
        b = env.step(np.zeros(7))[0]["agentview_image"]
        assert np.array_equal(first, again) and np.array_equal(a, b)
    assert alive() == 0
