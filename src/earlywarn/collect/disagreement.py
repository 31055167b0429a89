"""Action disagreement: a few extra policy samples on noisy copies of the image (never executed).

The study's baseline: ``samples`` extra actions per step on copies of the policy's (shifted)
image with Gaussian pixel noise of std ``sigma`` (original: 3 samples, σ = 0.02·255), scored by
the mean over action dimensions of the per-dimension variance. The noise comes from the shift's
seed sequence (:func:`earlywarn.collect.shifts.shift_rng`, stream
:data:`~earlywarn.collect.shifts.STREAM_DISAGREEMENT`), so it is reproducible per step.
"""
from __future__ import annotations

import numpy as np


def noisy_copies(img: np.ndarray, n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(S, S, 3) uint8 → (n, S, S, 3) uint8 copies with Gaussian pixel noise of std ``sigma``."""
    noise = rng.normal(0.0, float(sigma), size=(int(n),) + img.shape)
    return np.clip(np.rint(img[None].astype(np.float64) + noise), 0, 255).astype(np.uint8)


def disagreement_score(actions: np.ndarray) -> float:
    """(n, 7) actions → mean over dimensions of the per-dimension variance (ddof 0)."""
    a = np.asarray(actions, dtype=np.float64)
    return float(a.var(axis=0).mean())
