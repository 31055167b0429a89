"""Where a checkpoint's own actions part from the expert's labels, per episode of a DAgger file.

    python benchmarks/dagger_labels.py CHECKPOINT results/policy/minivla/stages/dagger0_task4.npz

For every rolled-out placement of the file (rule ``dagger_rollouts``): success, frames, the mean
|policy − expert| of the x/y/z and rotation dims, how often the gripper signs agree, and the mean
z of both (a policy that sits low while the expert says "rise" shows z ≈ 0 against z ≈ +1).
The policy's action is ``MiniVLA.act`` on the frame the file stores (the image it saw, its state).
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def compare(checkpoint: str, path: str) -> list:
    import torch

    from earlywarn.policies.minivla.policy import MiniVLA

    torch.set_num_threads(1)
    pol = MiniVLA.load(checkpoint)
    with np.load(path) as z:
        instr, ep, ex = str(z["instruction"]), z["episode"], z["actions"]
        succ = dict(zip(z["reset"].tolist(), z["success"].tolist()))
        pa = np.asarray([pol.act(z["images"][i], instr, z["proprio"][i]) for i in range(len(ex))])
    rows = []
    for r in sorted(set(ep.tolist())):
        m = ep == r
        d = np.abs(pa[m] - ex[m])
        rows.append({"placement": r, "success": bool(succ[r]), "frames": int(m.sum()),
                     "abs_xyz": [round(float(v), 3) for v in d[:, :3].mean(0)],
                     "abs_rot": round(float(d[:, 3:6].mean()), 3),
                     "gripper_agree": round(float((np.sign(pa[m, 6]) == np.sign(ex[m, 6])).mean()), 3),
                     "z_expert": round(float(ex[m, 2].mean()), 3), "z_policy": round(float(pa[m, 2].mean()), 3)})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dagger_file")
    a = ap.parse_args(argv)
    for row in compare(a.checkpoint, a.dagger_file):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
