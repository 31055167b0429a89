"""Visual shifts: the study's formulas, SeedSequence determinism, and (in real LIBERO) that a
shift changes only the policy's image, never the simulator, rewards or success rule."""
from __future__ import annotations

import numpy as np
import pytest

from helpers_rollout import tiny_config, tiny_policy  # noqa: F401  (sets MUJOCO_GL)

from earlywarn.collect import shifts
from earlywarn.collect.shifts import STREAM_DISAGREEMENT, STREAM_SHIFT, Shift, shift_rng

IMG = np.random.default_rng(0).integers(1, 256, size=(224, 224, 3), dtype=np.uint8)


def test_occlusion_is_a_black_square_of_the_study_side():
    out = Shift("occlusion", 0.35, seed=7, task=0)(IMG, reset=3, step=5)
    black = np.all(out == 0, axis=2)
    assert black.sum() == 78 * 78                       # int(224 * 0.35)
    ys, xs = np.nonzero(black)
    assert ys.max() - ys.min() == 77 and xs.max() - xs.min() == 77
    assert np.array_equal(out[~black], IMG[~black])     # the rest untouched
    assert shifts.occlusion_side(224, 0.01) == int(224 * 0.05)
    assert shifts.occlusion_side(224, 0.9) == int(224 * 0.6)
    assert shifts.occlusion_side(128, 0.35) == 44


def _displacement(out, size):
    """(dx, dy) of a jittered coordinate image: each pixel of the input holds its own (x, y)."""
    inside = out[..., 2] == 255                       # pixels that came from the image, not the fill
    ys, xs = np.nonzero(inside)
    y, x = ys[len(ys) // 2], xs[len(xs) // 2]
    return int(x - out[y, x, 0]), int(y - out[y, x, 1])


@pytest.mark.parametrize("size,m", [(128, 1), (224, 3), (256, 3)])
def test_jitter_range_scales_with_the_image_as_the_occlusion_side(size, m):
    """The study's m = int(8 s) + 1 = 3 px is for 224 px; at other sides it scales like the
    occlusion square (floored): read off the shifted images themselves, every offset in [-m, m]
    occurs and none beyond."""
    assert shifts.jitter_max(0.35, size) == max(1, int(size * (int(8 * 0.35) + 1) / 224)) == m
    assert shifts.occlusion_side(size, 0.35) == int(size * 0.35)
    yy, xx = np.mgrid[0:size, 0:size]
    coords = np.stack([xx, yy, np.full_like(xx, 255)], axis=-1).astype(np.uint8)   # x, y < 256
    seen = set()
    for step in range(400):
        out = Shift("jitter", 0.35, seed=7, task=0)(coords, reset=0, step=step)
        dx, dy = _displacement(out, size)
        assert np.array_equal(out, shifts.translate(coords, dx, dy))   # a pure translation, zero fill
        seen.add((dx, dy))
    assert {d for p in seen for d in p} == set(range(-m, m + 1))


def test_translate_moves_content_and_zero_fills():
    moved = shifts.translate(IMG, 2, -1)
    assert np.array_equal(moved[:-1, 2:], IMG[1:, :-2])
    assert not moved[:, :2].any() and not moved[-1:].any()


def test_color_gain_per_channel_in_range():
    flat = np.full((8, 8, 3), 100, np.uint8)
    lo, hi = 1 - 0.7 * 0.35, 1 + 0.7 * 0.35
    gains = []
    for step in range(50):
        out = Shift("color", 0.35, seed=7, task=1)(flat, reset=2, step=step)
        g = out[0, 0].astype(float) / 100
        assert np.all(out == out[0, 0])                 # one gain per channel
        assert np.all(g >= lo - 0.006) and np.all(g <= hi + 0.006)
        gains.append(g)
    assert np.ptp(np.array(gains), axis=0).min() > 0.2  # really drawn, per channel
    sat = Shift("color", 1.0, seed=7, task=1)(np.full((4, 4, 3), 250, np.uint8), 0, 0)
    assert sat.dtype == np.uint8 and sat.max() <= 255


def test_clean_is_identity_copy():
    out = Shift("clean", 0.35, seed=7, task=0)(IMG, 0, 0)
    assert np.array_equal(out, IMG) and out is not IMG


def test_seedsequence_determinism_streams_and_no_linear_collision():
    a = shift_rng(7, 0, 13, 110).integers(0, 2**62)
    assert a == shift_rng(7, 0, 13, 110).integers(0, 2**62)
    # the original code's seed + 1000*episode + step-style mix collides (flaw 8); ours does not
    assert a != shift_rng(7, 0, 0, 211).integers(0, 2**62)
    draws = {shift_rng(7, t, r, s).integers(0, 2**62) for t in range(3) for r in range(20)
             for s in range(60)}
    assert len(draws) == 3 * 20 * 60
    assert shift_rng(7, 0, 1, 2, STREAM_SHIFT).integers(0, 2**62) != \
        shift_rng(7, 0, 1, 2, STREAM_DISAGREEMENT).integers(0, 2**62)
    with pytest.raises(ValueError, match="reset"):
        shift_rng(7, 0, -1, 0)


def test_resample_step_vs_episode():
    step = Shift("occlusion", 0.35, seed=7, task=0, resample="step")
    ep = Shift("occlusion", 0.35, seed=7, task=0, resample="episode")
    s_outs = [step(IMG, 4, t) for t in range(6)]
    e_outs = [ep(IMG, 4, t) for t in range(6)]
    assert any(not np.array_equal(s_outs[0], o) for o in s_outs[1:])       # moves every step
    assert all(np.array_equal(e_outs[0], o) for o in e_outs[1:])           # fixed in the episode
    assert not np.array_equal(ep(IMG, 4, 0), ep(IMG, 5, 0))                # differs across resets


def test_bad_names_fail_with_the_key():
    with pytest.raises(ValueError, match=r"shift = 'blur' is not allowed \(allowed values: clean, occlusion, jitter, color"):
        Shift("blur", 0.35, 7, 0)
    with pytest.raises(ValueError, match=r"shift.resample = 'often'"):
        Shift("clean", 0.35, 7, 0, resample="often")
    with pytest.raises(ValueError, match="uint8"):
        Shift("occlusion", 0.35, 7, 0)(IMG.astype(np.float32), 0, 0)


def test_register_shift_adds_a_shift():
    @shifts.register_shift("invert_test", "Inverted")
    def invert(img, strength, rng):
        return 255 - img
    try:
        assert shifts.shift_labels()["invert_test"] == "Inverted"
        assert np.array_equal(Shift("invert_test", 0.35, 7, 0)(IMG, 0, 0), 255 - IMG)
        assert Shift("invert_test", 0.35, 7, 0).describe()["label"] == "Inverted"
    finally:
        shifts.SHIFTS.pop("invert_test")


# ---------------------------------------------------------------------------------------------
# real LIBERO: the shift changes only the policy's image
# ---------------------------------------------------------------------------------------------
class ScriptedActions:
    """A policy that runs the real (tiny) mini-VLA, so capture sees passes, but executes a fixed
    action sequence; it records every image it was given."""

    def __init__(self, actions):
        self.inner = tiny_policy(0)
        self.actions = actions
        self.images, self.i = [], 0
        self.policy_id, self.image_size = "scripted", self.inner.image_size

    def reset(self):
        self.i = 0

    def prepare(self, raw):
        return self.inner.prepare(raw)

    def state_from_obs(self, obs):
        return self.inner.state_from_obs(obs)

    def act(self, image, instruction, state=None):
        self.images.append(image.copy())
        self.inner.act(image, instruction, state)
        a = self.actions[self.i]
        self.i += 1
        return a

    def decoder_layers(self):
        return self.inner.decoder_layers()


@pytest.mark.libero
def test_shift_changes_only_the_policy_image():
    from earlywarn.policies.capture import ActivationCapture
    from earlywarn.collect.env import LiberoEnv
    from earlywarn.collect.rollout import run_episode

    n = 8
    rng = np.random.default_rng(3)
    actions = np.concatenate([rng.uniform(-1, 1, size=(n, 6)), np.ones((n, 1))], axis=1)
    actions[: n // 2, 6] = -1
    cfg = tiny_config(max_steps=n)
    runs = {}
    with LiberoEnv(cfg, 0) as env:
        for name in ("clean", "occlusion", "color"):
            pol = ScriptedActions(actions)
            states = []
            with ActivationCapture(pol.decoder_layers(), "all") as cap:
                res = run_episode(env, pol, Shift(name, 0.35, seed=7, task=0), cap, reset_id=1,
                                  seed=7, max_steps=n, on_step=lambda t: states.append(env.sim_state()))
            runs[name] = (res, np.stack(states), pol.images, env.task.instruction)
    clean, cstates, cimgs, cins = runs["clean"]
    for name in ("occlusion", "color"):
        res, states, imgs, ins = runs[name]
        assert np.array_equal(states, cstates), name                 # same simulator states
        assert np.array_equal(res.steps["reward"], clean.steps["reward"])
        assert np.array_equal(res.steps["done"], clean.steps["done"])
        assert res.row["success"] == clean.row["success"] and ins == cins
        assert np.array_equal(res.steps[[f"executed_{i}" for i in range(7)]].to_numpy(),
                              clean.steps[[f"executed_{i}" for i in range(7)]].to_numpy())
        # ... but the policy saw other images, and its activations differ
        assert all(not np.array_equal(a, b) for a, b in zip(imgs, cimgs)), name
        assert not np.array_equal(res.acts, clean.acts)
    # the occluded images are the clean ones with the square drawn
    occ_imgs = runs["occlusion"][2]
    sh = Shift("occlusion", 0.35, seed=7, task=0)
    assert all(np.array_equal(o, sh(c, 1, t)) for t, (o, c) in enumerate(zip(occ_imgs, cimgs)))
