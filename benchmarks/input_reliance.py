"""How far a mini-VLA checkpoint's action moves when its image, or its robot state, comes from
another demo episode.

    python benchmarks/input_reliance.py resources/minivla/policy.pt \
        results/policy/minivla/demos/task1_part1.npz --episodes 12 --steps 10 30 70

For each step t, the first ``--episodes`` episodes of the demo file give one row each (their
frame t); the greedy action (``MiniVLA.act_envs``: one batched 7-pass decode, unnormalised) is
computed three times: as recorded, with the image of the next episode (rolled by one) and with
the proprio of the next episode. Prints, per t, the mean |Δ| over the three arm position dims for the image swap
and for the proprio swap, the demo actions' own |Δ| between those episodes, and the policy's
|action − demo label|. A policy that ignores the scene moves little under the image swap.
Needs a checkpoint with the proprio token and demo files with a ``proprio`` array.
"""
from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("demo", help="one demo file of rule demos (images, proprio, actions, episode)")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--steps", type=int, nargs="+", default=[10, 30, 50, 70, 90])
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    import torch

    from earlywarn.policies.minivla.policy import MiniVLA

    torch.set_num_threads(a.threads)
    pol = MiniVLA.load(a.checkpoint)
    pol.model.eval()
    pol.threads = a.threads
    if not pol.uses_state:
        raise SystemExit(f"{a.checkpoint}: an image-only checkpoint has no proprio to swap")
    z = np.load(a.demo)
    img, prop, ep, act = z["images"], z["proprio"], z["episode"], z["actions"]
    instr = str(z["instruction"])
    eps = np.unique(ep)[:a.episodes]
    if len(eps) < 2:
        raise SystemExit(f"{a.demo}: needs at least 2 episodes, has {len(eps)}")
    start = {e: int(np.flatnonzero(ep == e)[0]) for e in eps}
    length = {e: int((ep == e).sum()) for e in eps}
    print(f"{a.checkpoint} on {a.demo} ({instr!r}), episodes {len(eps)}")
    print("| step | image swapped | proprio swapped | demo actions' own | policy vs demo |\n|---|---|---|---|---|")
    for t in a.steps:
        keep = [e for e in eps if t < length[e]]
        if len(keep) < 2:
            continue
        idx = np.array([start[e] + t for e in keep])
        other = np.roll(idx, 1)
        act_rows = lambda images, states: pol.act_envs(images, [instr] * len(images), list(states))[0]
        own = act_rows(img[idx], prop[idx])
        by_img = act_rows(img[other], prop[idx])
        by_prop = act_rows(img[idx], prop[other])
        d = lambda x, y: float(np.abs(x - y)[:, :3].mean())
        print(f"| {t} | {d(own, by_img):.3f} | {d(own, by_prop):.3f} | {d(act[idx], act[other]):.3f} | "
              f"{d(own, act[idx]):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
