"""Token identity of the mini-VLA's fused decode against the transformers decode on real rollouts.

    taskset -c 1 env OMP_NUM_THREADS=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl LP_NUM_THREADS=0 \\
        .venv/bin/python benchmarks/decode_identity.py [--tasks 4 0] [--shifts clean occlusion] \\
        [--resets 0 3] [--seed 7] [--max-steps 520] [--json out.json]

Runs the project's episode loop (``earlywarn.collect.rollout.run_episode``: real LIBERO with the
study's render settings, the shift, every layer captured, the detectors, action disagreement ON
with the config's samples and sigma) with the committed checkpoint decoding with
``decode="fused"`` (what the rollouts now run), and at EVERY step decodes the same inputs (the
shifted image, its noisy copies, the instruction, the robot state) a second time with
``decode="transformers"`` (``LlamaForCausalLM.forward`` per pass: the reference, bit-identical
in tokens and captures to the lean decode the rollouts ran before issue 44, on the 3277 steps of
``results/decode_identity_54374b3d.json``), before the fused call, so the step's capture is the
fused one's. Per step it compares the 7 action tokens of the executed row and of every
disagreement row, and the captured ``mlp.down_proj`` activations of all layers (float16) of the
two paths: bit-identical or not, how many values differ, their largest distance in float16 steps,
their largest difference relative to the layer's largest value, and whether every value is equal
within float16 storage (one float16 step, or within 1e-5 of its layer's largest magnitude where
float32 rounding of the same sums exceeds a step of a small value:
``tests/policies/test_fused_decode.py::_close``). The episode continues with the fused path's
action, as a rollout does. Prints the share of steps whose tokens are identical (and every step
that is not), and writes the summary, one record per episode and every differing step with
``--json``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def fp16_steps(a, b):
    """Elementwise distance of two float16 arrays in float16 steps (adjacent values 1 apart)."""
    import numpy as np

    def ordinal(x):
        i = np.asarray(x, dtype=np.float16).view(np.int16).astype(np.int64)
        return np.where(i < 0, -(i & 0x7FFF), i)
    return np.abs(ordinal(a) - ordinal(b))


class TwoWay:
    """The fused policy, which also decodes every call's inputs with the transformers path and
    records both (the capture ends on the fused call's passes)."""

    def __init__(self, fused, ref, cap):
        self.fused, self.ref, self.cap = fused, ref, cap
        self.steps: list = []

    def __getattr__(self, name):
        return getattr(self.fused, name)

    def _tokens(self, pol, images, instruction, state):
        import numpy as np
        return pol._tokens(np.ascontiguousarray(images), pol.prompt_tensor(instruction),
                           pol._proprio_tensor(state, len(images)))

    def _both(self, images, instruction, state):
        import numpy as np
        self.cap.reset()
        ref = self._tokens(self.ref, images, instruction, state)
        ref_acts = self.cap.collect()
        self.cap.reset()
        fused = self._tokens(self.fused, images, instruction, state)
        acts = self.cap.collect()           # the loop's own collect() reads the same passes again
        d = np.abs(acts.astype(np.float32) - ref_acts.astype(np.float32))
        scale = float(np.abs(ref_acts.astype(np.float32)).max())
        layer_scale = np.abs(ref_acts.astype(np.float32)).max(axis=-1, keepdims=True)
        steps = fp16_steps(acts, ref_acts)
        self.steps.append({"rows": int(len(images)), "identical": bool(np.array_equal(fused, ref)),
                           "executed_identical": bool(np.array_equal(fused[0], ref[0])),
                           "rows_differing": [int(i) for i in np.flatnonzero((fused != ref).any(1))],
                           "tokens_fused": fused.tolist(), "tokens_transformers": ref.tolist(),
                           "acts_identical": bool(np.array_equal(acts, ref_acts)),
                           "acts_values_differing": int((acts != ref_acts).sum()), "acts_values": int(acts.size),
                           "acts_max_fp16_steps": int(steps.max()),
                           "acts_max_rel_layer_diff": float((d / np.maximum(layer_scale, 1e-12)).max()),
                           "acts_within_fp16": bool(np.all((steps <= 1) | (d <= 1e-5 * layer_scale))),
                           "acts_max_abs_diff": float(d.max()), "acts_scale": scale})
        return self.fused.norm.unnormalize(self.fused.tokenizer.token_ids_to_action(fused))

    def act(self, image, instruction, state=None):
        import numpy as np
        return self._both(np.asarray(image)[None], instruction, state)[0]

    def act_with_samples(self, image, samples, instruction, state=None):
        import numpy as np
        image = np.asarray(image)
        out = self._both(np.concatenate([image[None], np.asarray(samples).reshape((-1,) + image.shape)]),
                         instruction, state)
        return out[0], out[1:]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", type=int, nargs="+", default=[4, 0])
    ap.add_argument("--shifts", nargs="+", default=["clean", "occlusion"])
    ap.add_argument("--resets", type=int, nargs=2, default=[0, 3])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--max-steps", type=int, default=None, help="default: config env.max_steps")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    import numpy as np
    import torch

    from earlywarn.collect.env import LiberoEnv
    from earlywarn.collect.rollout import run_episode
    from earlywarn.collect.shifts import Shift
    from earlywarn.config import load_config
    from earlywarn.policies.capture import ActivationCapture
    from earlywarn.policies.minivla.policy import MiniVLA

    torch.set_num_threads(1)
    ckpt = ROOT / "resources" / "minivla" / "policy.pt"
    fused = MiniVLA.load(ckpt, decode="fused")
    ref = MiniVLA(fused.model, fused.tokenizer, fused.norm, checkpoint=fused.checkpoint, sha256=fused.sha256,
                  proprio_norm=fused.proprio_norm, decode="transformers")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                                capture_output=True, text=True).stdout.strip())
    records, episodes = [], []
    t_start = time.time()
    for task in a.tasks:
        over = {"env": {"tasks": [task]}, "disagreement": {"enabled": True}}
        if a.max_steps:
            over["env"]["max_steps"] = a.max_steps
        cfg = load_config(overrides=over)
        dis = dict(cfg["disagreement"])
        with LiberoEnv(cfg, task) as env, ActivationCapture(fused.decoder_layers(), "all") as cap:
            for shift in a.shifts:
                sh = Shift(shift, cfg["shift"]["strength"], seed=a.seed, task=task, resample=cfg["shift"]["resample"])
                for r in range(*a.resets):
                    two = TwoWay(fused, ref, cap)
                    res = run_episode(env, two, sh, cap, reset_id=r, seed=a.seed, max_steps=int(cfg["env"]["max_steps"]),
                                      disagreement=dis, shift_name=shift)
                    for t, s in enumerate(two.steps):
                        records.append({"task": task, "shift": shift, "reset": r, "t": t, **s})
                    episodes.append({"task": task, "shift": shift, "reset": r, "steps": len(two.steps),
                                     "success": bool(res.row["success"]),
                                     "tokens_identical": sum(s["identical"] for s in two.steps),
                                     "acts_bit_identical": sum(s["acts_identical"] for s in two.steps),
                                     "acts_within_fp16": sum(s["acts_within_fp16"] for s in two.steps),
                                     "worst_acts_rel_diff": max((s["acts_max_abs_diff"] / max(s["acts_scale"], 1e-12)
                                                                 for s in two.steps), default=0.0)})
                    same = sum(s["identical"] for s in two.steps)
                    print(f"task {task} {shift} reset {r}: {len(two.steps)} steps, tokens identical on {same}, "
                          f"success {res.row['success']} ({time.time() - t_start:.0f} s)", flush=True)
    n = len(records)
    same = sum(s["identical"] for s in records)
    exe = sum(s["executed_identical"] for s in records)
    acts_same = sum(s["acts_identical"] for s in records)
    worst = max((s["acts_max_abs_diff"] / max(s["acts_scale"], 1e-12) for s in records), default=0.0)
    within = sum(s["acts_within_fp16"] for s in records)
    vals = sum(s["acts_values"] for s in records)
    vals_diff = sum(s["acts_values_differing"] for s in records)
    max_steps = max((s["acts_max_fp16_steps"] for s in records), default=0)
    worst_layer = max((s["acts_max_rel_layer_diff"] for s in records), default=0.0)
    print(f"\n{n} steps (tasks {a.tasks}, shifts {a.shifts}, resets [{a.resets[0]}, {a.resets[1]}), seed {a.seed}, "
          f"disagreement {dis['samples']} samples): all {1 + dis['samples']} rows' tokens identical on {same} "
          f"({100 * same / max(n, 1):.2f}%), executed row on {exe} ({100 * exe / max(n, 1):.2f}%); captured "
          f"activations bit-identical on {acts_same} ({100 * acts_same / max(n, 1):.2f}%), equal within float16 storage "
          f"on {within} ({100 * within / max(n, 1):.2f}%); {vals_diff} of {vals} values differ "
          f"({100 * vals_diff / max(vals, 1):.3f}%), at most {max_steps} float16 steps, worst |diff| / layer max "
          f"{worst_layer:.2e}, worst |diff| / step max {worst:.2e}")
    for s in records:
        if not s["identical"]:
            print(f"  differs: task {s['task']} {s['shift']} reset {s['reset']} t {s['t']} rows {s['rows_differing']}: "
                  f"fused {s['tokens_fused']} vs transformers {s['tokens_transformers']}")
    if a.json:
        Path(a.json).write_text(json.dumps({
            "command": " ".join(["benchmarks/decode_identity.py"] + (argv if argv is not None else sys.argv[1:])),
            "commit": commit, "dirty": dirty, "checkpoint_sha256": fused.sha256, "steps": n,
            "tokens_identical": same, "executed_identical": exe, "acts_bit_identical": acts_same,
            "acts_within_fp16": within, "acts_values": vals, "acts_values_differing": vals_diff,
            "acts_max_fp16_steps": max_steps, "worst_acts_rel_layer_diff": worst_layer,
            "worst_acts_rel_diff": worst, "wall_s": round(time.time() - t_start, 1), "episodes": episodes,
            "differing": [s for s in records if not s["identical"]]}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
