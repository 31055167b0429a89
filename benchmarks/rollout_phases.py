"""Where in the task a rolled-out episode stops following the demonstrations: its grasps.

    python benchmarks/rollout_phases.py results/policy/minivla/stages/dagger0_task1.npz \
        --demos results/policy/minivla/demos/task1_part*.npz --hold-mm 30

Reads the robot states (``proprio``: eef xyz, orientation, the two finger joints) that rule
``dagger_rollouts`` and rule ``demos`` store per frame. A grasp is the first frame of a run of
closing fingers (the opening shrinks by > 2 mm in a step; runs closer than 5 frames are one);
15 frames later it is a **hold** if the opening is still above ``--hold-mm`` (an object between
the fingers), else a **miss**. Prints one JSON line per demo episode (the first ``--demo-episodes``)
and per rolled-out placement: success, the grasps as (frame, hold|miss, eef x, y, z), and the
frame of the first release after a hold. Pick ``--hold-mm`` per object: the flat boxes of task 1
hold at 42 mm, the cans of task 0 at 55-80 mm, a mug or bowl rim at 4-6 mm (then the measure
cannot tell a rim hold from a miss).
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def opening(proprio: np.ndarray) -> np.ndarray:
    """(n, 11) robot states → (n,) finger opening in m (the two finger joints' difference)."""
    return proprio[:, 9] - proprio[:, 10]


def grasps(proprio: np.ndarray, hold_mm: float) -> list:
    """(n, 11) robot states of one episode → [(frame, "hold"|"miss", x, y, z), ...]."""
    w = opening(proprio)
    closing = np.nonzero(np.diff(w) < -0.002)[0]
    starts = [int(c) for i, c in enumerate(closing) if i == 0 or c - closing[i - 1] > 5]
    out = []
    for c in starts:
        if c + 15 < len(w):
            x, y, z = (round(float(v), 3) for v in proprio[c, :3])
            out.append((c, "hold" if w[c + 15] * 1000 > hold_mm else "miss", x, y, z))
    return out


def first_release(proprio: np.ndarray, after: int) -> int | None:
    """First frame after ``after`` where the opening grows by > 2 mm in a step."""
    up = np.nonzero(np.diff(opening(proprio)[after:]) > 0.002)[0]
    return int(after + up[0]) if len(up) else None


def release_after_first_hold(proprio: np.ndarray, hold_mm: float, g: list | None = None) -> int | None:
    """The first release after the episode's first hold (15 frames after its grasp), or None
    without a hold. ``g``: the episode's :func:`grasps`, if already computed."""
    g = grasps(proprio, hold_mm) if g is None else g
    hold = next((f for f, k, *_ in g if k == "hold"), None)
    return None if hold is None else first_release(proprio, hold + 15)


def episodes(path: str):
    with np.load(path) as z:
        ep, prop = z["episode"], z["proprio"]
        succ = dict(zip(z["reset"].tolist(), z["success"].tolist())) if "success" in z.files else {}
        for e in np.unique(ep):
            yield int(e), succ.get(int(e)), prop[ep == e]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rollouts", help="a dagger_rollouts file (stages/dagger{r}_task{t}.npz)")
    ap.add_argument("--demos", nargs="*", default=[], help="demo files of the same task, for reference")
    ap.add_argument("--demo-episodes", type=int, default=3, help="demo episodes to print")
    ap.add_argument("--hold-mm", type=float, default=30.0, help="opening above which a grasp holds something")
    a = ap.parse_args(argv)
    shown = 0
    for path in a.demos:
        for e, _, p in episodes(path):
            if shown >= a.demo_episodes:
                break
            g = grasps(p, a.hold_mm)
            print(json.dumps({"demo": e, "frames": len(p), "grasps": g,
                              "release": release_after_first_hold(p, a.hold_mm, g)}))
            shown += 1
    for e, ok, p in episodes(a.rollouts):
        g = grasps(p, a.hold_mm)
        print(json.dumps({"placement": e, "success": ok, "frames": len(p), "grasps": g,
                          "release": release_after_first_hold(p, a.hold_mm, g)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
