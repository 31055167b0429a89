"""Token identity of the mini-VLA's lean decode against the transformers decode on real rollouts.

    taskset -c 1 env OMP_NUM_THREADS=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl LP_NUM_THREADS=0 \\
        .venv/bin/python benchmarks/decode_identity.py [--tasks 4 0] [--shifts clean occlusion] \\
        [--resets 0 3] [--seed 7] [--max-steps 520] [--json out.json]

Runs the project's episode loop (``earlywarn.collect.rollout.run_episode``: real LIBERO with the
study's render settings, the shift, every layer captured, the detectors, action disagreement ON
with the config's samples and sigma) with the committed checkpoint decoding with
``decode="lean"`` (what the rollouts now run), and at EVERY step decodes the same inputs (the
shifted image, its noisy copies, the instruction, the robot state) a second time with
``decode="transformers"`` (``LlamaForCausalLM.forward`` per pass: the path before the lean
decode), before the lean call, so the step's capture is the lean one's. Per step it compares
the 7 action tokens of the executed row and of every disagreement row, and the captured
``mlp.down_proj`` activations of all layers (fp16) of the two paths. The episode continues with
the lean path's action, as a rollout does. Prints the share of steps whose tokens are identical
(and every step that is not), and writes the summary, one record per episode and every
differing step with ``--json``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class TwoWay:
    """The lean policy, which also decodes every call's inputs with the transformers path and
    records both (the capture ends on the lean call's passes)."""

    def __init__(self, lean, ref, cap):
        self.lean, self.ref, self.cap = lean, ref, cap
        self.steps: list = []

    def __getattr__(self, name):
        return getattr(self.lean, name)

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
        lean = self._tokens(self.lean, images, instruction, state)
        acts = self.cap.collect()           # the loop's own collect() reads the same passes again
        d = np.abs(acts.astype(np.float32) - ref_acts.astype(np.float32))
        scale = float(np.abs(ref_acts.astype(np.float32)).max())
        self.steps.append({"rows": int(len(images)), "identical": bool(np.array_equal(lean, ref)),
                           "executed_identical": bool(np.array_equal(lean[0], ref[0])),
                           "rows_differing": [int(i) for i in np.flatnonzero((lean != ref).any(1))],
                           "tokens_lean": lean.tolist(), "tokens_transformers": ref.tolist(),
                           "acts_identical": bool(np.array_equal(acts, ref_acts)),
                           "acts_max_abs_diff": float(d.max()), "acts_scale": scale})
        return self.lean.norm.unnormalize(self.lean.tokenizer.token_ids_to_action(lean))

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
    lean = MiniVLA.load(ckpt, decode="lean")
    ref = MiniVLA(lean.model, lean.tokenizer, lean.norm, checkpoint=lean.checkpoint, sha256=lean.sha256,
                  proprio_norm=lean.proprio_norm, decode="transformers")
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
        with LiberoEnv(cfg, task) as env, ActivationCapture(lean.decoder_layers(), "all") as cap:
            for shift in a.shifts:
                sh = Shift(shift, cfg["shift"]["strength"], seed=a.seed, task=task, resample=cfg["shift"]["resample"])
                for r in range(*a.resets):
                    two = TwoWay(lean, ref, cap)
                    res = run_episode(env, two, sh, cap, reset_id=r, seed=a.seed, max_steps=int(cfg["env"]["max_steps"]),
                                      disagreement=dis, shift_name=shift)
                    for t, s in enumerate(two.steps):
                        records.append({"task": task, "shift": shift, "reset": r, "t": t, **s})
                    episodes.append({"task": task, "shift": shift, "reset": r, "steps": len(two.steps),
                                     "success": bool(res.row["success"]),
                                     "tokens_identical": sum(s["identical"] for s in two.steps),
                                     "acts_bit_identical": sum(s["acts_identical"] for s in two.steps),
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
    print(f"\n{n} steps (tasks {a.tasks}, shifts {a.shifts}, resets [{a.resets[0]}, {a.resets[1]}), seed {a.seed}, "
          f"disagreement {dis['samples']} samples): all {1 + dis['samples']} rows' tokens identical on {same} "
          f"({100 * same / max(n, 1):.2f}%), executed row on {exe} ({100 * exe / max(n, 1):.2f}%); captured "
          f"activations bit-identical on {acts_same} ({100 * acts_same / max(n, 1):.2f}%), worst |diff| / scale {worst:.2e}")
    for s in records:
        if not s["identical"]:
            print(f"  differs: task {s['task']} {s['shift']} reset {s['reset']} t {s['t']} rows {s['rows_differing']}: "
                  f"lean {s['tokens_lean']} vs transformers {s['tokens_transformers']}")
    if a.json:
        Path(a.json).write_text(json.dumps({
            "command": " ".join(["benchmarks/decode_identity.py"] + (argv if argv is not None else sys.argv[1:])),
            "commit": commit, "dirty": dirty, "checkpoint_sha256": lean.sha256, "steps": n,
            "tokens_identical": same, "executed_identical": exe, "acts_bit_identical": acts_same,
            "worst_acts_rel_diff": worst, "wall_s": round(time.time() - t_start, 1), "episodes": episodes,
            "differing": [s for s in records if not s["identical"]]}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
