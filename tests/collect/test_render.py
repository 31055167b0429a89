"""Render settings (``env.render``, ``env.observables``): what they may change and what not.

Unit: the vertex-clustering simplifier on a synthetic mesh. Real LIBERO: frustum culling gives
bit-identical frames while the arm moves in and out of view; the study settings (no
multisampling, culling, simplified visual meshes, only the read observables) leave the
simulation bit-identical to LIBERO's own rendering under a fixed action sequence, while the
images differ only slightly; a bad observable name is a one-line error.
"""
from __future__ import annotations

import numpy as np
import pytest

from helpers_rollout import tiny_config

from earlywarn.collect.render import RenderSettings, simplify_mesh

UPSTREAM = RenderSettings(multisample=4, frustum_cull=False, mesh_cell=0.0)


def _grid_mesh(n=40, size=0.1):
    """A wavy (n x n)-vertex sheet of side ``size`` m, two triangles per quad."""
    u = np.linspace(0, size, n)
    x, y = np.meshgrid(u, u, indexing="ij")
    z = 0.01 * np.sin(40 * x) * np.cos(30 * y)
    vert = np.stack([x, y, z], -1).reshape(-1, 3)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + 1, i.ravel() + n, i.ravel() + n + 1
    face = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return vert, face


def test_simplify_mesh_keeps_fine_meshes_and_bounds_the_error():
    vert, face = _grid_mesh()
    keep, new_face, rep, cen = simplify_mesh(vert, face, 1e-5)     # finer than the mesh: no change
    assert np.array_equal(keep, np.arange(len(face))) and np.array_equal(new_face, face)
    assert np.allclose(cen[np.argsort(rep)], vert[np.sort(rep)])
    cell = 0.01
    keep, new_face, rep, cen = simplify_mesh(vert, face, cell)
    assert 0 < len(keep) < len(face) // 4
    assert set(np.unique(new_face)) <= set(rep.tolist())           # corners are representatives
    assert np.all(new_face[:, 0] != new_face[:, 1]) and np.all(new_face[:, 1] != new_face[:, 2])
    assert np.all(new_face[:, 0] != new_face[:, 2])                 # no degenerate triangle
    canon = {tuple(np.roll(f, -int(np.argmin(f)))) for f in new_face}
    assert len(canon) == len(new_face)                              # no repeated triangle
    # every original vertex lies within one cell diagonal of its cell's centroid
    label = {tuple(k): j for j, k in enumerate(np.floor(vert[rep] / cell).astype(int))}
    moved = [np.linalg.norm(v - cen[label[tuple(np.floor(v / cell).astype(int))]]) for v in vert]
    assert max(moved) <= cell * np.sqrt(3)
    # the winding of a surviving triangle is preserved (normals keep pointing the same way)
    n0 = np.cross(vert[face[keep, 1]] - vert[face[keep, 0]], vert[face[keep, 2]] - vert[face[keep, 0]])
    pos = {r: cen[j] for j, r in enumerate(rep)}
    P = np.array([[pos[i] for i in f] for f in new_face])
    n1 = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    assert (np.einsum("ij,ij->i", n0, n1) > 0).mean() > 0.95


def _drive(env, n_up=25):
    """Scripted motion that takes the gripper out of the agentview frame and back."""
    frames, states, rewards, obs_log = [], [], [], []
    start = env.eef_pos()
    for target in (start + [0, 0, 0.45], start + [0.0, 0.35, 0.3], start):
        for _ in range(n_up):
            err = target - env.eef_pos()
            a = np.zeros(7)
            a[:3] = np.clip(err / 0.05 * 1.5, -1, 1)
            a[6] = -1.0
            obs, r, done, _ = env.step(a)
            states.append(env.sim_state())
            rewards.append((r, done))
            frames.append(obs["agentview_image"].copy())
            obs_log.append({k: np.array(obs[k]) for k in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")})
    return frames, states, rewards, obs_log


@pytest.mark.libero
def test_frustum_culling_is_exact_and_physics_untouched():
    """Study settings vs LIBERO's own rendering, same actions: identical sim states, rewards and
    proprio observations; culled frames bit-identical to unculled renders of the same state."""
    from earlywarn.collect.env import LiberoEnv

    cfg = tiny_config(tasks=(4,), over={"env": {"camera_size": 128}})
    runs = {}
    for name, st, ob in (("upstream", UPSTREAM, "all"), ("study", None, None)):
        with LiberoEnv(cfg, 4, settings=st, observables=ob) as env:
            env.reset(0, 7)
            if name == "study":
                assert env.render_info["culling"] == "on"
                assert env.render_info["faces_after"] < 0.6 * env.render_info["faces_before"]
                culler = env._culler
                ctx = env.inner.sim._render_context_offscreen
                cam = env.inner.sim.model.camera_name2id("agentview")
                same, n_culled = [], []
                orig_step = env.step

                def step(a):                     # after each step: culled vs unculled render
                    out = orig_step(a)
                    ids = culler.outside(cam, 128, 128)
                    n_culled.append(len(ids))
                    ctx.render(128, 128, camera_id=cam)
                    culled = ctx.read_pixels(128, 128)
                    culler.uncull_render(128, 128, camera_id=cam)
                    same.append(np.array_equal(culled, ctx.read_pixels(128, 128)))
                    return out
                env.step = step
            runs[name] = _drive(env)
            env.reset(1, 7)                      # a second reset (the compiled model reused): the settings hold
            second = _drive(env, n_up=6)
            runs[name] = tuple(a + b for a, b in zip(runs[name], second))
            keys = set(env.inner._get_observations())
        runs[name] = runs[name] + (keys,)
    up, st = runs["upstream"], runs["study"]
    assert all(same) and len(same) == 75 + 18
    assert max(n_culled) > min(n_culled) and max(n_culled) > 0     # geoms left and re-entered the view
    assert all(np.array_equal(a, b) for a, b in zip(up[1], st[1]))  # sim states after every step
    assert up[2] == st[2]                                           # rewards, done
    for a, b in zip(up[3], st[3]):
        assert all(np.array_equal(a[k], b[k]) for k in a)           # proprio the policy reads
    diff = np.mean([np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(up[0], st[0])])
    assert 0 < diff < 3.0                                           # the image changed a little
    assert {"agentview_image", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"} <= st[4]
    assert "robot0_joint_pos" in up[4] and "robot0_joint_pos" not in st[4]


@pytest.mark.libero
def test_unknown_observable_is_a_one_line_error():
    from earlywarn.collect.env import EnvError, LiberoEnv

    cfg = tiny_config(over={"env": {"observables": ["agentview_image", "robot0_eef_speed"]}})
    with pytest.raises(EnvError, match=r"^env.observables has 'robot0_eef_speed', which task libero_10/0 "
                                       r"does not have \(allowed values: all, or some of .*robot0_eef_pos"):
        LiberoEnv(cfg, 0, render=False)
