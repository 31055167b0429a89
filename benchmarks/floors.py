"""Floors of issues 32 and 44's loop and time targets: what the committed mini-VLA's arithmetic costs on
this CPU with nothing else in the step, and what the bare simulator steps of a study cost.

    taskset -c 1 env OMP_NUM_THREADS=1 PYTHONPATH=src .venv/bin/python benchmarks/floors.py \\
        [--checkpoint resources/minivla/policy.pt] [--task 4] [--calls 200] [--rounds 5] \\
        [--episodes paper_outputs/episodes.csv --live-steps 106447 --bare-ms 0=40.4 1=45.2 ...] \\
        [--out benchmarks/results/floors.md]

No simulator runs here: the policy is timed in isolation (one torch thread, a fixed 128 px
image, the task's instruction and a robot state; the cost of the arithmetic does not depend on
the pixels), so every figure is a LOWER bound of what the same call costs inside the rollout
loop, where rendering between two steps evicts the caches. CPU time (``time.process_time``),
the least over ``--rounds`` rounds of ``--calls`` calls each:

* **policy**: ``MiniVLA.act`` with every decoder layer's ``mlp.down_proj`` input captured
  (:class:`~earlywarn.policies.capture.ActivationCapture`, collected after each call): what the
  target "policy step <= 10 ms" times, less ``prepare`` and the shift;
* **policy + samples**: ``MiniVLA.act_with_samples`` with the study's ``disagreement.samples``
  noisy copies (:func:`~earlywarn.collect.disagreement.noisy_copies` drawn from a generator each
  call, as the loop does) in one batched decode; the difference is the samples' cost (target
  <= 6 ms more);
* its parts: the noise draw alone; the image encoder (``patch_embeddings``) at batch 1 and
  1 + samples; the policy's own 7-pass decode of the prefix (``MiniVLA._decode``: the fused one,
  :class:`~earlywarn.policies.minivla.fused.FusedDecoder`) at batch 1 and 1 + samples;
* the core's float32 matrix-product rate (a 1024^3 ``torch.mm``), the encoder's convolution
  FLOPs and the decoder's over the prefix: their time if they ran at that rate;
* the ATen operators one ``act`` issues (counted by a ``TorchDispatchMode``) and the CPU cost of
  a trivial one: the dispatch a decode of that many operators cannot avoid.

The floors printed are the arithmetic at the product rate plus that dispatch (the policy), and
the samples' encoder images and prefix rows at the product rate plus their noise draw.

With ``--episodes`` (a study's ``episodes.csv``: per-task control steps of its passive
episodes), ``--live-steps`` (its live episodes' steps, costed at the passive mean) and
``--bare-ms`` (the bare study step per task, ``benchmarks/rollout.py``), it also gives the
study's rollout floor: the bare steps alone, and at the loop target (1.5x the bare step), on
``--cores`` cores.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from earlywarn import provenance

ROOT = Path(__file__).resolve().parents[1]
# LIBERO-10's instructions (../shared/study/libero10_tasks.txt): the prompt's length sets the prefix
INSTRUCTIONS = {
    0: "put both the alphabet soup and the tomato sauce in the basket",
    1: "put both the cream cheese box and the butter in the basket",
    2: "turn on the stove and put the moka pot on it",
    4: "put the white mug on the left plate and put the yellow and white mug on the right plate",
    6: "put the white mug on the plate and put the chocolate pudding to the right of the plate",
}


def cpu_ms(fn, calls: int, rounds: int) -> float:
    """The least over ``rounds`` of the CPU ms of one call (``calls`` calls a round, 10 warm-up):
    what the call costs undisturbed (on a shared VM the median moves by tens of percent)."""
    for _ in range(10):
        fn()
    out = []
    for _ in range(rounds):
        t = time.process_time()
        for _ in range(calls):
            fn()
        out.append((time.process_time() - t) / calls * 1e3)
    return min(out)


def conv_flops(model) -> int:
    """Multiply-adds x 2 of the image encoder's convolutions at the model's image size."""
    total, s = 0, model.cfg.image_size
    for m in model.vision_backbone.net:
        if isinstance(m, torch.nn.Conv2d):
            s = (s + 2 * m.padding[0] - m.kernel_size[0]) // m.stride[0] + 1
            total += 2 * m.in_channels * m.out_channels * m.kernel_size[0] * m.kernel_size[1] * s * s
    return total


def decoder_flops(model, L: int) -> int:
    """Multiply-adds x 2 of the decoder layers' products over an L-position prefix (projections,
    MLP, q k^T and attention x v)."""
    c = model.cfg
    per_pos = 2 * (4 * c.hidden * c.hidden + 3 * c.hidden * c.intermediate)
    return c.layers * (L * per_pos + 2 * 2 * L * L * c.hidden)


def count_ops(fn) -> int:
    """ATen operator calls of one ``fn()`` (a ``TorchDispatchMode`` that counts and forwards)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Count(TorchDispatchMode):
        n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Count.n += 1
            return func(*args, **(kwargs or {}))

    with Count():
        fn()
    return Count.n


def policy_floors(checkpoint: str, task: int, samples: int, sigma: float, calls: int, rounds: int) -> dict:
    from earlywarn.collect.disagreement import noisy_copies
    from earlywarn.policies.capture import ActivationCapture
    from earlywarn.policies.minivla.policy import MiniVLA

    torch.set_num_threads(1)
    policy = MiniVLA.load(checkpoint)
    model = policy.model
    rng = np.random.default_rng(0)
    size = policy.image_size
    image = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    state = rng.normal(size=11)
    instruction = INSTRUCTIONS[task]
    noise_rng = np.random.default_rng(1)
    r = {"sha256": policy.sha256 or "?", "task": task, "samples": samples, "sigma": sigma,
         "image_size": size, "layers": len(policy.decoder_layers()), "hidden": model.cfg.hidden}

    with ActivationCapture(policy.decoder_layers(), layers="all") as cap:
        def act():
            cap.reset()
            policy.act(image, instruction, state)
            cap.collect()

        def act_samples():
            cap.reset()
            policy.act_with_samples(image, noisy_copies(image, samples, sigma, noise_rng), instruction, state)
            cap.collect()

        r["policy"] = cpu_ms(act, calls, rounds)
        r["policy_samples"] = cpu_ms(act_samples, calls, rounds)
    r["noise"] = cpu_ms(lambda: noisy_copies(image, samples, sigma, noise_rng), calls, rounds)

    prompt = policy.prompt_tensor(instruction)
    with torch.inference_mode():
        for b, tag in ((1, "1"), (1 + samples, "n")):
            img = torch.from_numpy(np.ascontiguousarray(np.repeat(image[None], b, axis=0)))
            proprio = policy._proprio_tensor(state, b)
            r[f"encoder_{tag}"] = cpu_ms(lambda: model.patch_embeddings(img), calls, rounds)
            x = model.prefix_embeddings(img, prompt.expand(b, -1), proprio)
            r[f"decode_{tag}"] = cpu_ms(lambda: policy._decode(x), calls, rounds)     # act's own (fused) decode
        r["prefix_len"] = int(x.shape[1])
        img1 = torch.from_numpy(np.ascontiguousarray(image[None]))
        r["ops_act"] = count_ops(lambda: policy.act(image, instruction, state))
        r["ops_encoder"] = count_ops(lambda: model.patch_embeddings(img1))
        t = torch.randn(1, model.cfg.hidden)
        r["op_us"] = cpu_ms(lambda: torch.add(t, t), 2000, rounds) * 1e3
        a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
        r["gemm_gflops"] = 2 * 1024 ** 3 / (cpu_ms(lambda: torch.mm(a, b), 20, rounds) * 1e6)
    r["conv_mflop"] = conv_flops(model) / 1e6
    r["prefix_mflop"] = decoder_flops(model, r["prefix_len"]) / 1e6
    r["encoder_at_peak"] = r["conv_mflop"] / r["gemm_gflops"]            # ms (MFLOP / GFLOP/s)
    return r


def study_floor(episodes: str, live_steps: int, bare_ms: dict, cores: int) -> dict:
    import pandas as pd

    d = pd.read_csv(episodes)
    steps = d.groupby("task")["n_steps"].sum().to_dict()
    missing = sorted(set(steps) - set(bare_ms))
    if missing:
        raise SystemExit(f"floors: --bare-ms has no bare step for task(s) {missing} of {episodes}")
    passive_s = sum(steps[t] * bare_ms[t] for t in steps) / 1e3
    mean_ms = passive_s * 1e3 / sum(steps.values())
    total_s = passive_s + live_steps * mean_ms / 1e3
    return {"steps": {int(t): int(n) for t, n in steps.items()}, "live_steps": live_steps,
            "mean_bare_ms": mean_ms, "bare_core_h": total_s / 3600, "cores": cores,
            "bare_wall_h": total_s / 3600 / cores, "target_wall_h": 1.5 * total_s / 3600 / cores}


def report(r: dict, s: dict | None, argv: list, calls: int, rounds: int) -> str:
    extra = r["policy_samples"] - r["policy"]
    enc_extra, dec_extra = r["encoder_n"] - r["encoder_1"], r["decode_n"] - r["decode_1"]
    n = r["samples"]
    prefix_peak = r["prefix_mflop"] / r["gemm_gflops"]
    policy_peak = r["encoder_at_peak"] + prefix_peak + r["ops_act"] * r["op_us"] / 1e3
    samples_peak = n * (r["encoder_at_peak"] + prefix_peak) + r["noise"]
    git = provenance.git_state(ROOT)
    commit = (git["commit"] or "?")[:7]
    dirty = bool(git["dirty"])
    lines = [
        "# floors -- what issues 32 and 44's loop and time targets cost at the least on this machine",
        "",
        f"Command: `{' '.join(['benchmarks/floors.py'] + argv)}` (one torch thread; the process may run on "
        f"{len(os.sched_getaffinity(0))} of {os.cpu_count()} cores)",
        "",
        f"- {datetime.now(timezone.utc):%Y-%m-%d %H:%M:%S} UTC; commit {commit}{' (dirty)' if dirty else ''}; "
        f"{platform.node()}, {platform.processor() or platform.machine()}, torch {torch.__version__}",
        f"- mini-VLA {r['sha256'][:8]}, {r['image_size']} px, {r['layers']} decoder layers captured, "
        f"task {r['task']}'s instruction (prefix {r['prefix_len']} positions), {n} samples, sigma {r['sigma']}",
        "",
        f"CPU ms per call, in isolation (a lower bound of the same call inside the loop; the least of "
        f"{rounds} rounds of {calls} calls):",
        "",
        "| | batch 1 | batch 1 + samples | samples' extra |",
        "| --- | ---: | ---: | ---: |",
        f"| `act` with every layer captured (target <= 10 ms) / `act_with_samples` (target <= 6 ms more) "
        f"| {r['policy']:.2f} | {r['policy_samples']:.2f} | **{extra:.2f}** |",
        f"| image encoder (`patch_embeddings`) | {r['encoder_1']:.2f} | {r['encoder_n']:.2f} | {enc_extra:.2f} |",
        f"| fused 7-pass decode of the prefix | {r['decode_1']:.2f} | {r['decode_n']:.2f} | {dec_extra:.2f} |",
        f"| noise draw (`noisy_copies`, {n} copies) | | | {r['noise']:.2f} |",
        "",
        f"- Float32 matrix product (1024^3): {r['gemm_gflops']:.1f} GFLOP/s. The encoder's convolutions: "
        f"{r['conv_mflop']:.1f} MFLOP an image, {r['encoder_at_peak']:.2f} ms at that rate "
        f"(measured {r['encoder_1']:.2f} ms at batch 1).",
        f"- The decoder's products over the {r['prefix_len']}-position prefix: {r['prefix_mflop']:.1f} MFLOP a row, "
        f"{prefix_peak:.2f} ms at that rate (measured: the whole 7-pass decode {r['decode_1']:.2f} ms at batch 1).",
        f"- Operator calls: `act` (capture off) issues {r['ops_act']} ATen operators ({r['ops_encoder']} of them the encoder); "
        f"a trivial one (`torch.add` of two 1 x {r['hidden']} rows) costs {r['op_us']:.1f} us of CPU: "
        f"{r['ops_act'] * r['op_us'] / 1e3:.2f} ms of dispatch alone.",
        f"- **Policy floor** at the product rate, dispatch included: {r['encoder_at_peak']:.2f} + {prefix_peak:.2f} + "
        f"{r['ops_act'] * r['op_us'] / 1e3:.2f} = **{policy_peak:.2f} ms** (measured {r['policy']:.2f} ms).",
        f"- **Samples' floor**: their encoder images, prefix rows and noise: measured {enc_extra:.2f} + "
        f"{dec_extra:.2f} + {r['noise']:.2f} = {enc_extra + dec_extra + r['noise']:.2f} ms; at the product rate "
        f"{n} x ({r['encoder_at_peak']:.2f} + {prefix_peak:.2f}) + {r['noise']:.2f} = **{samples_peak:.2f} ms**.",
    ]
    if s is not None:
        lines += [
            "",
            f"Study rollout floor ({s['cores']} cores): passive steps per task {s['steps']}, "
            f"{s['live_steps']} live steps at the passive mean bare step {s['mean_bare_ms']:.1f} ms:",
            "",
            "| | hours |",
            "| --- | ---: |",
            f"| bare steps, core-hours | {s['bare_core_h']:.2f} |",
            f"| bare steps, wall on {s['cores']} cores | **{s['bare_wall_h']:.2f}** |",
            f"| at the loop target (1.5 x bare), wall on {s['cores']} cores | **{s['target_wall_h']:.2f}** |",
        ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=str(ROOT / "resources" / "minivla" / "policy.pt"))
    ap.add_argument("--task", type=int, default=4, choices=sorted(INSTRUCTIONS))
    ap.add_argument("--samples", type=int, default=3)
    ap.add_argument("--sigma", type=float, default=5.1)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--episodes", default=None, help="a study's episodes.csv (per-task passive steps)")
    ap.add_argument("--live-steps", type=int, default=0, help="the study's live-episode steps")
    ap.add_argument("--bare-ms", nargs="*", default=[], metavar="TASK=MS", help="bare study step per task")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--out", default=None, help="write the markdown report here")
    a = ap.parse_args(argv)
    bare = {}
    for item in a.bare_ms:
        task, _, ms = item.partition("=")
        try:                            # without '=' ms is '' and float() refuses it too
            bare[int(task)] = float(ms)
        except ValueError:
            raise SystemExit(f"floors: --bare-ms {item!r} is not TASK=MS") from None
    r = policy_floors(a.checkpoint, a.task, a.samples, a.sigma, a.calls, a.rounds)
    s = study_floor(a.episodes, a.live_steps, bare, a.cores) if a.episodes else None
    text = report(r, s, argv, a.calls, a.rounds)
    print(text, end="")
    if a.out:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
