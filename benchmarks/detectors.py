"""Failure detectors on scripted episodes in real LIBERO scenes (physics only), one table.

    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/detectors.py [--resets 0 20] [--tasks 0 1 2 3 4]

* **placements above plates** (task 4): the scripted expert lets each mug go 10 cm above its
  plate (``release_above 0.10``). A drop event for a mug that ends on its plate is a false drop
  (the study's criteria, fall > 6 cm and > 12 cm from the hand, are met in mid-air);
* **real drops** (task 4): the expert grasps the first mug and carries it; the script then lifts
  it 15 cm more and opens the gripper over the table. Reported: steps from the first step the
  mug is out of the hand to the drop event (the acceptance: within 5);
* **the expert as it is** (``--tasks``): every event the detectors raise in the expert's own
  episodes, successful or not (a successful episode's events are discarded by the study, but
  they show what the detectors make of sensible behaviour).
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from helpers_rollout import Scripted, expert_run, tiny_config  # noqa: E402


def _run(env, reset_id, **kw):
    from earlywarn.collect.detectors import EventDetector, read_state, target_predicates

    preds = target_predicates(env.task.goal, env.task.targets)
    det = EventDetector(env.task.targets, env.task.objects)
    log = []

    def on_step(t):
        st = read_state(env, preds)
        det.update(t, st)
        log.append(st)

    ex = expert_run(env, reset_id, on_step=on_step, **kw)
    return det, log, ex


def placements(env, resets):
    rows = []
    for r in resets:
        det, log, _ = _run(env, r, release_above=0.10)
        det.end(len(log) - 1, False, False)
        placed = {m: bool(log[-1].placed[m]) for m in env.task.targets}
        drops = [e for e in det.events if e["kind"] == "drop"]
        rows.append({"reset": r, "placed": sum(placed.values()), "drops": len(drops),
                     "false_drops": sum(placed[e["object"]] for e in drops),
                     "events": ",".join(f"{e['kind']}@{e['t']}" for e in det.events) or "-"})
    return rows


def real_drops(env, resets):
    from earlywarn.collect.detectors import SETTLE_STEPS, EventDetector, read_state, target_predicates

    rows = []
    for r in resets:
        _, log, _ = _run(env, r, until=lambda ex: ex.phase == "PickPlace:carry")
        held = [m for m in env.task.targets if m in log[-1].held]
        if not held:
            rows.append({"reset": r, "held": False})
            continue
        t0, preds = len(log), target_predicates(env.task.goal, env.task.targets)
        det = EventDetector(env.task.targets, env.task.objects)
        trace = []

        def on_step(t):
            st = read_state(env, preds)
            det.update(t0 + t, st)
            trace.append(st)
        s = Scripted(env, on_step, gripper=1.0)
        s.goto(env.eef_pos() + [0, 0, 0.15])
        s.hold(SETTLE_STEPS + 10, gripper=-1.0)
        out = t0 + max(i for i, st in enumerate(trace) if held[0] in st.held) + 1
        drops = [e for e in det.events if e["kind"] == "drop" and e["object"] == held[0]]
        rows.append({"reset": r, "held": True, "found_after": (drops[0]["t"] - out) if drops else None})
    return rows


def expert_events(suite_cfg, tasks, resets):
    from earlywarn.collect.env import LiberoEnv

    out = {}
    for task in tasks:
        with LiberoEnv(suite_cfg, task, render=False) as env:
            kinds, succ = collections.Counter(), 0
            for r in resets:
                det, log, _ = _run(env, r)
                succ += int(env.check_success())
                kinds.update(e["kind"] for e in det.events)
            out[task] = (succ, len(resets), dict(kinds))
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
    found = [r["found_after"] for r in rd if r["held"]]
    print(f"mug held in {len(found)}/{len(rd)} episodes; steps from out of the hand to the drop event: "
          f"{found}; all within 5: {all(f is not None and 0 <= f <= 5 for f in found)}\n")
    if a.tasks:
        print("## the expert as it is\n\n| task | expert success | detector events (all episodes) |\n|---|---|---|")
        for task, (s, n, kinds) in expert_events(tiny_config(tasks=tuple(a.tasks), max_steps=520), a.tasks,
                                                 resets).items():
            print(f"| {task} | {s}/{n} | {kinds or '-'} |")
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
