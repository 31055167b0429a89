"""Visual shifts on the policy's canonical image (the study's formulas, PROTOCOL.md).

A shift maps the canonical (S, S, 3) uint8 image that ``policy.prepare`` returns to another
(S, S, 3) uint8 image; the simulator, the instruction and the success rule never see it.
Its randomness comes from :func:`shift_rng`, a ``numpy.random.SeedSequence`` over
``(seed, task, reset, step)`` (no linear mix of the four, which collides: flaw 8).

With strength ``s``:

- ``clean``      the image unchanged;
- ``occlusion``  black square of side ``int(S * clip(s, 0.05, 0.6))`` at a uniformly random
  position (78 px for S=224, s=0.35);
- ``jitter``     integer translation (dx, dy) in ``[-m, m]``, exposed pixels zero; the study's
  ``m = int(8 s) + 1`` (3 px at s=0.35) is for its 224-px image, so like the occlusion side it
  scales with the image: ``m = max(1, int(S * (int(8 s) + 1) / 224))`` (1 px at S=128, 3 at 256);
- ``color``      per-channel gain ``U(1 - 0.7 s, 1 + 0.7 s)``, rounded and clipped to uint8.

``resample="step"`` (the study) redraws every step; ``"episode"`` draws once per episode
(step fixed to 0). A new shift is one function decorated with :func:`register_shift` (name and
display label): collections may record it (the config schema's shift keys take their names
from :data:`SHIFTS`: :mod:`earlywarn.registries`) and ``tab_success`` shows it under its label.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict

import numpy as np

#: stream ids inside one (seed, task, reset, step) seed sequence
STREAM_SHIFT = 0
STREAM_DISAGREEMENT = 1



@dataclass(frozen=True)
class RegisteredShift:
    name: str
    label: str                       # display label in the paper tables ("Camera jitter")
    fn: Callable                     # fn(image (S,S,3) uint8, strength, rng) -> (S,S,3) uint8


#: every registered shift by name, in registration order (the order of the tables' rows)
SHIFTS: Dict[str, RegisteredShift] = {}


def register_shift(name: str, label: str):
    """Decorator: register ``fn(image (S,S,3) uint8, strength, rng) -> (S,S,3) uint8`` as shift
    ``name``, shown as ``label`` in the paper tables."""
    def deco(fn):
        SHIFTS[name] = RegisteredShift(name, label, fn)
        return fn
    return deco


def shift_labels() -> dict:
    """{shift name: display label} of every registered shift, in registration order."""
    return {n: r.label for n, r in SHIFTS.items()}


def shift_rng(seed: int, task: int, reset: int, step: int, stream: int = STREAM_SHIFT) -> np.random.Generator:
    """Generator determined by (seed, task, reset, step) and a stream id.

    ``SeedSequence`` hashes the whole entropy tuple, so distinct tuples give independent
    streams (unlike ``seed + 1000*episode + step``-style mixes)."""
    for name, v in (("seed", seed), ("task", task), ("reset", reset), ("step", step)):
        if int(v) < 0:
            raise ValueError(f"shift: {name} = {v} must be >= 0")
    ss = np.random.SeedSequence(entropy=[int(seed), int(task), int(reset), int(step)], spawn_key=(int(stream),))
    return np.random.Generator(np.random.PCG64(ss))


def _check(img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"shift: expected an (H, W, 3) uint8 image, got {img.shape} {img.dtype}")
    return img


@register_shift("clean", "Clean")
def clean(img: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    return _check(img).copy()


def occlusion_side(size: int, strength: float) -> int:
    return int(size * float(np.clip(strength, 0.05, 0.6)))


@register_shift("occlusion", "Occlusion")
def occlusion(img: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    h, w, _ = _check(img).shape
    side = occlusion_side(min(h, w), strength)
    y0 = int(rng.integers(0, h - side + 1))
    x0 = int(rng.integers(0, w - side + 1))
    out = img.copy()
    out[y0:y0 + side, x0:x0 + side] = 0
    return out


STUDY_SIZE = 224     # the side of the image the study's shift formulas were written for


def jitter_max(strength: float, size: int = STUDY_SIZE) -> int:
    """Largest |dx|, |dy| of the jitter on an image of side ``size``: the study's
    ``int(8 s) + 1`` at 224 px, scaled with the side as the occlusion square is (floored, >= 1)."""
    return max(1, int(size * (int(8 * strength) + 1) / STUDY_SIZE))


def translate(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """Shift content by dx columns (right +) and dy rows (down +); exposed pixels zero."""
    h, w, _ = img.shape
    out = np.zeros_like(img)
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    if abs(dx) < w and abs(dy) < h:
        out[yd, xd] = img[ys, xs]
    return out


@register_shift("jitter", "Camera jitter")
def jitter(img: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    h, w, _ = _check(img).shape
    m = jitter_max(strength, min(h, w))
    dx, dy = (int(v) for v in rng.integers(-m, m + 1, size=2))
    return translate(img, dx, dy)


@register_shift("color", "Color shift")
def color(img: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    _check(img)
    gain = rng.uniform(1.0 - 0.7 * strength, 1.0 + 0.7 * strength, size=3)
    out = np.rint(img.astype(np.float32) * gain.astype(np.float32))
    return np.clip(out, 0, 255).astype(np.uint8)


class Shift:
    """A configured shift: ``Shift("occlusion", 0.35, seed=7, task=0)(img, reset, step)``.

    Parameters
    ----------
    name : registered shift name.
    strength : s in [0, 1].
    seed, task : fixed parts of the RNG key.
    resample : ``"step"`` (redraw every step) or ``"episode"`` (one draw per episode).
    """

    def __init__(self, name: str, strength: float, seed: int, task: int, resample: str = "step"):
        if name not in SHIFTS:
            raise ValueError(f"shift = {name!r} is not allowed (allowed values: {', '.join(SHIFTS)})")
        if resample not in ("step", "episode"):
            raise ValueError(f"shift.resample = {resample!r} is not allowed (allowed values: step, episode)")
        self.name, self.strength = name, float(strength)
        self.seed, self.task, self.resample = int(seed), int(task), resample
        self._fn = SHIFTS[name].fn

    def rng(self, reset: int, step: int) -> np.random.Generator:
        return shift_rng(self.seed, self.task, reset, step if self.resample == "step" else 0)

    def __call__(self, img: np.ndarray, reset: int, step: int) -> np.ndarray:
        """(S, S, 3) uint8 → (S, S, 3) uint8 for episode ``reset`` at control step ``step``."""
        return self._fn(img, self.strength, self.rng(reset, step))

    def describe(self) -> dict:
        return {"shift": self.name, "label": SHIFTS[self.name].label, "strength": self.strength,
                "resample": self.resample}
