"""Rotation helpers shared by the scripted expert and the mini-VLA's proprio token (numpy only).

Quaternions are ``(x, y, z, w)``, as robosuite's observations (``robot0_eef_quat``) give them.
"""
from __future__ import annotations

import numpy as np


def quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion ``(x, y, z, w)``."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rotvec_from_mat(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of rotation matrix ``R`` (3,)."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    if np.pi - ang < 1e-3:  # near pi: axis from the symmetric part
        M = (R + np.eye(3)) / 2.0
        ax = np.sqrt(np.clip(np.diag(M), 0, None))
        i = int(np.argmax(ax))
        ax = M[:, i] / max(np.sqrt(M[i, i]), 1e-9)
        return ax / np.linalg.norm(ax) * ang
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return v / (2.0 * np.sin(ang)) * ang


def rotz(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about the z axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def wrap_pi(a):
    """Angle(s) ``a`` wrapped into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi
