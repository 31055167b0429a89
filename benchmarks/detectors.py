"""Failure detectors on scripted episodes in real LIBERO scenes (physics only), one table.

    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/detectors.py [--resets 0 20] [--tasks 0 1 2 3 4]

* **placements above plates** (task 4): the scripted expert lets each mug go 10 cm above its
  plate (``release_above 0.10``). A drop event for a mug that ends on its plate is a false drop
  (the study's criteria, fall > 6 cm and > 12 cm from the hand, are met in mid-air);
* **real drops** (task 4): the expert grasps the first mug and carries it; the script then lifts
  it 15 cm more and opens the gripper over the table. Reported: the drop's onset and the step its
  fall was seen, counted from the first step the mug is out of the hand (within 5);
* **the expert as it is** (``--tasks``): every event the detectors raise in the expert's own
  episodes, successful or not: pauses (stalls it recovered from) and recovered drops are what
  the detectors make of sensible behaviour; a successful episode gets no failure.

The world rows are those the rollout records (``LiberoEnv.world_state``); the detectors are the
label stage's (``earlywarn.analysis.detectors``, default thresholds).
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from helpers_rollout import Scripted, expert_run, tiny_config  # noqa: E402


def _world(env, rows):
    import pandas as pd

    from earlywarn.analysis.detectors import EpisodeWorld
    return EpisodeWorld(pd.DataFrame(rows), env.world_spec())


def _run(env, reset_id, **kw):
    """The expert's episode from ``reset_id``: its world rows as the rollout records them."""
    rows = []
    ex = expert_run(env, reset_id, on_step=lambda t: rows.append(env.world_state()), **kw)
    return rows, ex


def _events(ew, success):
    from earlywarn.analysis.detectors import DetectorParams, detect_episode
    return detect_episode(ew, success, False, DetectorParams())


def _fmt(events):
    return ",".join(f"{e['kind']}@{e['t_onset']}" + ("(r)" if e.get("recovered") and e["kind"] != "pause" else "")
                    for e in events) or "-"


def placements(env, resets):
    rows = []
    for r in resets:
        w, _ = _run(env, r, release_above=0.10)
        ew = _world(env, w)
        res = _events(ew, bool(ew.sat[:, -1].all()))
        placed = {m: bool(ew.placed(m)[-1]) for m in ew.targets}
        drops = [e for e in res["events"] if e["kind"] == "drop"]
        rows.append({"reset": r, "placed": sum(placed.values()), "drops": len(drops),
                     "false_drops": sum(placed[e["object"]] for e in drops), "events": _fmt(res["events"])})
    return rows


def real_drops(env, resets):
    from earlywarn.analysis.detectors import DetectorParams

    P = DetectorParams()
    rows = []
    for r in resets:
        w, _ = _run(env, r, until=lambda ex: ex.phase == "PickPlace:carry")
        held = [m for m in _world(env, w).targets if _world(env, w).held(m, P)[-1]]
        if not held:
            rows.append({"reset": r, "held": False})
            continue
        s = Scripted(env, lambda t: w.append(env.world_state()), gripper=1.0)
        s.goto(env.eef_pos() + [0, 0, 0.15])
        s.hold(P.settle_steps + 10, gripper=-1.0)
        ew = _world(env, w)
        out = int(np.flatnonzero(ew.held(held[0], P))[-1]) + 1
        res = _events(ew, False)
        drops = [e for e in res["events"] if e["kind"] == "drop" and e["object"] == held[0]]
        rows.append({"reset": r, "held": True, "onset_after": (drops[0]["t_onset"] - out) if drops else None,
                     "seen_after": (drops[0]["t_seen"] - out) if drops else None,
                     "failure": (res["failure"] or {}).get("kind")})
    return rows


def expert_events(suite_cfg, tasks, resets):
    from earlywarn.collect.env import LiberoEnv

    out = {}
    for task in tasks:
        with LiberoEnv(suite_cfg, task, render=False) as env:
            kinds, succ, n_steps = collections.Counter(), 0, []
            for r in resets:
                w, _ = _run(env, r)
                ok = bool(env.check_success())
                succ += int(ok)
                res = _events(_world(env, w), ok)
                kinds.update(e["kind"] + ("" if e["kind"] == "pause" or not e.get("recovered") else " (recovered)")
                             for e in res["events"])
                n_steps.append(len(w))
            out[task] = (succ, len(resets), dict(kinds), sum(n_steps) / len(n_steps))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resets", type=int, nargs=2, default=[0, 20])
    ap.add_argument("--tasks", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    a = ap.parse_args(argv)
    from earlywarn.collect.env import LiberoEnv

    resets = list(range(*a.resets))
    cfg = tiny_config(tasks=(4,), max_steps=360)
    t0 = time.time()
    with LiberoEnv(cfg, 4, render=False) as env:
        pl = placements(env, resets)
        rd = real_drops(env, resets)
    print(f"## task 4, mugs released 10 cm above their plates (init states {a.resets[0]}-{a.resets[1] - 1})\n")
    print("| reset | mugs placed | drop events | false drops | events |\n|---|---|---|---|---|")
    for r in pl:
        print(f"| {r['reset']} | {r['placed']}/2 | {r['drops']} | {r['false_drops']} | {r['events']} |")
    print(f"\ntotal: {sum(r['placed'] for r in pl)}/{2 * len(pl)} mugs placed, "
          f"{sum(r['false_drops'] for r in pl)} false drops\n")
    print("## task 4, a mug let go 15 cm above the carry height over the table\n")
    onset = [r["onset_after"] for r in rd if r["held"]]
    seen = [r["seen_after"] for r in rd if r["held"]]
    print(f"mug held in {len(onset)}/{len(rd)} episodes; drop onset minus the first step out of the hand: {onset}; "
          f"the fall seen after: {seen} steps (all within 5: {all(f is not None and 0 <= f <= 5 for f in seen)}); "
          f"failure kinds: {collections.Counter(r.get('failure') for r in rd if r['held'])}\n")
    if a.tasks:
        print("## the expert as it is\n\n| task | expert success | mean steps | detector events (all episodes) |\n"
              "|---|---|---|---|")
        for task, (s, n, kinds, steps) in expert_events(tiny_config(tasks=tuple(a.tasks), max_steps=520), a.tasks,
                                                        resets).items():
            print(f"| {task} | {s}/{n} | {steps:.0f} | {kinds or '-'} |")
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
