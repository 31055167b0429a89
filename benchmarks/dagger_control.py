"""Control (and variants) of a DAgger round: continue a checkpoint on the demo frames only, or
on the demos plus given DAgger files cut to their first ``--first`` frames per episode (or to
the ``--after-release`` frames after each episode's first release of a held object), exactly
as rule ``train_dagger`` continues it (fresh AdamW, constant ``train.dagger.lr``, mixed batches,
``train.dagger.steps`` steps, batch-order stream 100 + round), then roll it out like rule
``dagger_rollouts`` of the next round (same placements, same seed) for every task.

    MUJOCO_GL=egl python benchmarks/dagger_control.py --from results/policy/minivla/stages/bc.pt \
        --demos results/policy/minivla/demos/*.npz --out control/ --config-set train.dagger.steps=2000

Writes ``control.pt`` (+ ``.prov.json``) and ``control_task{t}.npz`` under ``--out`` and prints one
JSON line per step. Tasks run in ``--jobs`` processes (one core each).
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def _roll(args):
    cfg, ck, task, round_i, out = args
    from earlywarn.training.train import dagger_rollouts

    return dagger_rollouts(cfg, ck, task, round_i, out, progress=False)


def main(argv=None) -> int:
    import yaml

    from earlywarn.config import load_config
    from earlywarn.training.train import Trainer, _write

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="init", required=True, help="checkpoint to continue (a round's input)")
    ap.add_argument("--demos", nargs="+", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--dagger", nargs="*", default=[], help="DAgger files to add (default: none, the control)")
    cut = ap.add_mutually_exclusive_group()
    cut.add_argument("--first", type=int, default=None, help="keep at most this many frames of each DAgger episode")
    cut.add_argument("--after-release", type=int, default=None, metavar="N",
                    help="keep only the N frames of each DAgger episode from its first release after a hold "
                         "(benchmarks/rollout_phases.py; episodes without one add nothing)")
    ap.add_argument("--hold-mm", type=float, default=30.0, help="with --after-release: the hold threshold")
    ap.add_argument("--repeat", type=int, default=1, help="add the kept DAgger frames this many times")
    ap.add_argument("--roll-tasks", type=int, nargs="*", default=None, help="tasks to roll out (default env.tasks)")
    ap.add_argument("--round", type=int, default=0, help="the DAgger round being controlled (default 0)")
    ap.add_argument("--config", default=None)
    ap.add_argument("--config-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a dotted config override, e.g. train.dagger.steps=2000")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    over: dict = {}
    for kv in a.config_set:
        k, v = kv.split("=", 1)
        d = over
        *head, last = k.split(".")
        for h in head:
            d = d.setdefault(h, {})
        d[last] = yaml.safe_load(v)
    cfg = load_config(a.config, overrides=over)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    dcfg = cfg["train"]["dagger"]
    t0 = time.time()
    tr = Trainer(cfg, a.demos, progress=True, init_from=a.init, stream=(100 + a.round,))
    added = 0
    if a.dagger:
        import numpy as np

        from earlywarn.training.train import first_frames, load_dagger

        d = load_dagger(a.dagger)
        ep = np.concatenate([np.load(f)["episode"] + 10**6 * i for i, f in enumerate(a.dagger)])
        keep = np.ones(len(ep), bool)
        if a.first is not None:
            keep = first_frames(ep, a.first)
        if a.after_release is not None:
            from rollout_phases import release_after_first_hold

            for e in np.unique(ep):
                idx = np.nonzero(ep == e)[0]
                rel = release_after_first_hold(d["proprio"][idx], a.hold_mm)
                pos = np.arange(len(idx))
                keep[idx] = False if rel is None else (pos >= rel) & (pos < rel + a.after_release)
        sel = np.tile(np.nonzero(keep)[0], a.repeat)        # one add_frames: it copies the whole frame store
        tr.add_frames(d["images"][sel], d["actions"][sel], [d["instructions"][i] for i in sel],
                      d["proprio"][sel], train_gripper=dcfg["gripper_labels"] == "expert")
        added = len(sel)
        print(json.dumps({"dagger_frames": added, "of": int(len(keep))}), flush=True)
    tr.train_steps(int(dcfg["steps"]), desc="control", lr=float(dcfg["lr"]))
    ck = out / "control.pt"
    print(json.dumps(_write(tr, cfg, list(a.demos) + list(a.dagger) + [a.init], ck, out / "control.prov.json",
                            "dagger_control", t0, {"dagger_frames": added, "first": a.first,
                                                   "after_release": a.after_release, "repeat": a.repeat})), flush=True)
    tasks = cfg["env"]["tasks"] if a.roll_tasks is None else a.roll_tasks
    jobs = [(cfg, str(ck), int(t), a.round + 1, str(out / f"control_task{t}.npz")) for t in tasks]
    with ProcessPoolExecutor(a.jobs) as ex:
        for s in ex.map(_roll, jobs):
            print(json.dumps(s), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
