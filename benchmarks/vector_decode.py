"""Batched decode across environments on one GPU (issue 16): env-steps/s of the vector rollout
for N = 1, 2, 4, 8 environment worker processes, and greedy tokens per environment across two
runs of the same N.

What runs is the project's own code path: :class:`earlywarn.collect.vector.VectorRollout`
(spawned env worker processes, each running ``earlywarn.collect.rollout.run_episode``; one
policy process calling ``OpenVLA.act_envs`` once per step for all of them, all-layer
``ActivationCapture`` split back per environment) around an
:class:`earlywarn.policies.openvla.policy.OpenVLA` whose weights are random and 7B-shaped:

* decoder: ``benchmarks/capture_gpu.py``'s ``build_model`` (Llama-2-7B shape: 32 layers, hidden
  4096, MLP 11008, vocab 32064, bf16, SDPA), its lm_head rows outside the 256 action bins set
  to zero so the greedy tokens are action tokens (as in the tiny test checkpoint);
* vision: the tiny test checkpoint's modules (``tests/policies/tiny_openvla``): one 14 px
  strided conv to 256 patches of ``--vision-dim`` and the two-layer projector to 4096 (a
  stand-in for OpenVLA's fused DINOv2 + SigLIP ViTs, whose cost is NOT included);
* processor and tokenizer: the tiny checkpoint's (character-level tokenizer with "▁" at id
  29871): the OpenVLA prompt of a LIBERO-10 instruction is ~110 tokens here, so prefixes are
  ~370 positions instead of OpenVLA's ~290 (the prefill costs a little more than OpenVLA's).

Environment: :class:`earlywarn.collect.vector.StandInEnv` (LIBERO's scenes are too large to carry
to the GPU machine): each step spends ``--step-cost`` seconds (default 0.1 s, LIBERO's measured
rendered step on a CPU, ``docs/rollout.md``) busy on the CPU (``--cost-mode spin``) and returns a
random 256 px camera image whose content follows the executed actions. Warm-up steps and
resets cost nothing here (``num_steps_wait: 0``); episodes never end early, so every batch has
N rows.

Config: the project's own ``config.yaml`` through :func:`earlywarn.config.load_config` (the
schema's validation and defaults, as the workflow loads it), with only what the stand-in
needs overridden (:data:`OVERRIDES` and ``env.max_steps``, ``rollout.envs``): so the workers
read every key a study's workers read (``capture.frames`` as the study sets it), and a key
the vector path starts to need cannot be missing here (``tests/collect/test_vector_bench.py``
runs ``--tiny`` in ``make test``).

Between batches (issue 43): :class:`earlywarn.collect.vector.VectorStats` ``.profile`` splits
each timed batch's wait into the last worker's env step, ``prepare``, ``encode`` and request
packing, and the transport to the policy process; the policy process's own parts
(shared-memory views, the batched call, the replies) are timed too.

Rates: env steps of the timed batches over their wall time (``VectorStats.rate``: from the end
of the last warm-up batch to the end of the last batch), one episode of ``--warmup + --steps``
steps per environment. ``serial`` is today's path (``rollout.envs: 1``: ``run_episode`` in the
policy's own process, no workers). Each N runs ``--repeats`` times; tokens and captured
activations per environment are compared between the runs.

Usage (GPU)::

    PYTHONPATH=src python benchmarks/vector_decode.py --out benchmarks/results/vector_decode.md

``--tiny`` builds a small model (CPU works, without CUDA graphs) to check the script.
``--no-crosscheck`` skips the batched-vs-single-row token comparison (information only).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests" / "policies"))

import capture_gpu  # noqa: E402  (the 7B-shaped model builder)

from earlywarn.collect.vector import StandInEnv, VectorRollout, standin_factory  # noqa: E402
from earlywarn.policies.capture import ActivationCapture  # noqa: E402
from earlywarn.policies.openvla.policy import OpenVLA  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", default="1,2,4,8", help="N values, comma separated")
    p.add_argument("--decode", default="eager,fast", help="decode paths, comma separated (eager, fast)")
    p.add_argument("--steps", type=int, default=24, help="timed steps per environment")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps per environment first")
    p.add_argument("--repeats", type=int, default=2, help="runs per (decode, N) (tokens compared between them)")
    p.add_argument("--step-cost", type=float, default=0.1, help="seconds per stand-in env step")
    p.add_argument("--cost-mode", default="spin", choices=["spin", "sleep"])
    p.add_argument("--camera", type=int, default=256)
    p.add_argument("--vision-dim", type=int, default=1024)
    p.add_argument("--no-serial", action="store_true", help="skip the serial (rollout.envs: 1) rows")
    p.add_argument("--no-crosscheck", action="store_true", help="skip the batched vs single-row token check")
    p.add_argument("--gap-budget-ms", type=float, default=25.0,
                   help="acceptance: time between batches at the largest N <= step cost + this")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tiny", action="store_true", help="small model, for checking the script (CPU ok)")
    p.add_argument("--device", default=None)
    p.add_argument("--out", default=None, help="write the markdown results here")
    p.add_argument("--git", default=None, help="commit to record (default: the checkout's, provenance.git_state)")
    a = p.parse_args(argv)
    a.envs = [int(x) for x in a.envs.split(",") if x.strip()]
    a.decode = [x.strip() for x in a.decode.split(",") if x.strip()]
    return a


# -- the policy -----------------------------------------------------------------------------
class StandInPrismatic(torch.nn.Module):
    """OpenVLA's module layout where the backend reads it (vision_backbone, projector,
    language_model, get_input_embeddings, config.text_config / pad_to_multiple_of /
    n_action_bins), around a given decoder."""

    def __init__(self, lm, vision_dim: int, pad_to_multiple_of: int = 64):
        super().__init__()
        from types import SimpleNamespace

        from tiny_openvla.modeling_tiny_openvla import TinyProjector, TinyVisionBackbone

        p = next(lm.parameters())
        self.vision_backbone = TinyVisionBackbone(224, 14, vision_dim).to(p.device, p.dtype)
        self.projector = TinyProjector(vision_dim, lm.config.hidden_size).to(p.device, p.dtype)
        self.language_model = lm
        self.config = SimpleNamespace(text_config=lm.config, pad_to_multiple_of=pad_to_multiple_of,
                                      n_action_bins=256, pad_token_id=0, _attn_implementation="sdpa")
        self.requires_grad_(False)

    def get_input_embeddings(self):
        return self.language_model.get_input_embeddings()

    @torch.no_grad()
    def generate(self, input_ids, attention_mask=None, pixel_values=None, max_new_tokens=7, **kw):
        """What OpenVLA's ``generate`` does for one prompt (the serial eager path): the
        multimodal prefix, then the decoder's greedy ``generate``; returns prompt + new ids."""
        from earlywarn.policies.openvla.fastdecode import prismatic_prefix_embeds

        emb = prismatic_prefix_embeds(self, input_ids, pixel_values)
        mask = torch.ones(emb.shape[:2], dtype=torch.long, device=emb.device)
        new = self.language_model.generate(inputs_embeds=emb, attention_mask=mask, max_new_tokens=max_new_tokens,
                                           pad_token_id=0, **kw)
        return torch.cat([input_ids, new[:, -max_new_tokens:]], dim=1)


def build_policy(a, device, decode: str, lm=None):
    from tiny_openvla.build import build_tokenizer, norm_stats_entry
    from tiny_openvla.processing_tiny_openvla import TinyImageProcessor, TinyProcessor

    if lm is None:
        ma = capture_gpu.parse_args(["--tiny"] if a.tiny else [])
        ma.seed = a.seed
        lm = capture_gpu.build_model(ma, device)
        V = lm.config.vocab_size
        with torch.no_grad():               # greedy tokens land on the 256 action bins
            lm.lm_head.weight[:V - 64 - 256].zero_()
            lm.lm_head.weight[V - 64:].zero_()
    V = lm.config.vocab_size
    torch.manual_seed(a.seed + 1)
    vla = StandInPrismatic(lm, 32 if a.tiny else a.vision_dim)
    tok = build_tokenizer(V - 64, 29871 if V - 64 > 29871 else None)
    proc = TinyProcessor(TinyImageProcessor(224), tok)
    dtype = "bfloat16" if device.type == "cuda" else "float32"
    return OpenVLA(vla, proc, {"libero_10": norm_stats_entry(a.seed)}, decode=decode, device=str(device),
                   dtype=dtype, camera_size=a.camera)


#: what the benchmark changes in the project's config.yaml: the stand-in's camera, no warm-up
#: steps, every layer captured, no action disagreement (OpenVLA's shards record none)
OVERRIDES = {"env": {"num_steps_wait": 0, "tasks": [0]}, "capture": {"layers": "all"},
             "disagreement": {"enabled": False}}


def bench_cfg(a, max_steps: int, n: int = 1) -> dict:
    """The project's config (``config.yaml``, validated with the registries' names, as the
    workflow loads it) with :data:`OVERRIDES`, ``env.camera_size``, ``env.max_steps`` and
    ``rollout.envs`` = ``n``."""
    from earlywarn.config import deep_merge, load_config
    from earlywarn.registries import names

    over = deep_merge(OVERRIDES, {"env": {"camera_size": a.camera, "max_steps": int(max_steps)},
                                  "rollout": {"envs": int(n)}})
    return load_config(None, over, names=names())


# -- one run --------------------------------------------------------------------------------
def run_vector(a, pol, n: int):
    from earlywarn.collect.shifts import Shift

    cfg = bench_cfg(a, a.warmup + a.steps, n)
    toks = {w: [] for w in range(n)}
    acts = {w: hashlib.sha256() for w in range(n)}
    batch_ms = []

    def on_batch(kind, workers, actions, caps):
        for k, w in enumerate(workers):
            toks[w].append(pol.last_tokens[k].copy())
            acts[w].update(np.ascontiguousarray(caps[k]).tobytes())

    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        vec = VectorRollout(cfg, pol, Shift("clean", 0.35, seed=7, task=0), cap, task=0, seed=7,
                            resets=list(range(n)), n_envs=n, on_batch=on_batch,
                            env_factory=standin_factory(step_cost=a.step_cost, cost_mode=a.cost_mode))
        results = dict(vec)
    st = vec.stats
    timed = [b for b in st.batches if b[0] == "act"][a.warmup:]
    prof = [p for p in st.profile if p["kind"] == "act"][a.warmup:]
    batch_ms = [(b[3] - b[2]) * 1e3 for b in timed]
    gaps = [(timed[i][2] - timed[i - 1][3]) * 1e3 for i in range(1, len(timed))]
    assert all(r.row["n_steps"] == a.warmup + a.steps for r in results.values())
    parts = {k[:-2]: statistics.median(p[k] * 1e3 for p in prof) for k in PROFILE_KEYS
             if prof and all(p[k] is not None for p in prof)}
    return {"rate": st.rate(skip=a.warmup), "batch_ms": statistics.median(batch_ms),
            "gap_ms": statistics.median(gaps) if gaps else float("nan"), "parts": parts,
            "pickled": sum(p["pickled"] for p in prof),
            "tokens": {w: np.stack(v) for w, v in toks.items()},
            "acts": {w: h.hexdigest() for w, h in acts.items()}}


#: VectorStats.profile parts reported (ms, median over the timed batches)
PROFILE_KEYS = ("gap_s", "work_s", "env_s", "prepare_s", "encode_s", "pack_s", "transport_s", "unpack_s",
                "decode_s", "reply_s")


def run_serial(a, pol):
    from earlywarn.collect.rollout import run_episode
    from earlywarn.collect.shifts import Shift

    cfg = bench_cfg(a, a.warmup + a.steps)
    stamps = []
    env = StandInEnv(cfg, 0, step_cost=a.step_cost, cost_mode=a.cost_mode)
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        run_episode(env, pol, Shift("clean", 0.35, seed=7, task=0), cap, reset_id=0, seed=7,
                    max_steps=a.warmup + a.steps, disagreement=cfg["disagreement"],
                    frames=bool(cfg["capture"]["frames"]), on_step=lambda t: stamps.append(time.perf_counter()))
    return {"rate": a.steps / (stamps[-1] - stamps[a.warmup - 1])}


def crosscheck(a, pol, n: int) -> tuple[int, int]:
    """Rows of one batched ``act_tokens_envs`` of ``n`` stand-in images whose 7 tokens equal
    the row's own single-row ``act_tokens`` (information: in bf16 a batch of n rows runs other
    matmul kernels than one row, so near-tied greedy tokens may flip)."""
    env = StandInEnv(bench_cfg(a, 1), 0, step_cost=0.0)
    fe = pol.frontend()
    imgs = np.stack([fe.prepare(env.reset(r, 7)["agentview_image"]) for r in range(n)])
    instr = env.task.instruction
    batched, _ = pol.act_tokens_envs(imgs, [instr] * n)
    return sum(int(np.array_equal(batched[i], pol.act_tokens(imgs[i], instr))) for i in range(n)), n


# -- main -----------------------------------------------------------------------------------
def _fmt(x, nd=1):
    return "" if x is None or x != x else f"{x:.{nd}f}"


def main(argv=None):
    a = parse_args(argv)
    device = torch.device(a.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.set_num_threads(1 if device.type == "cpu" else max(1, min(4, os.cpu_count() or 1)))
    lines: list[str] = []

    def out(s=""):
        print(s, flush=True)
        lines.append(s)

    import transformers
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    t0 = time.perf_counter()
    cfg0 = bench_cfg(a, a.warmup + a.steps)
    pols = {}
    for d in a.decode:
        pols[d] = build_policy(a, device, d, lm=pols[a.decode[0]].vla.language_model if pols else None)
    lm = pols[a.decode[0]].vla.language_model
    n_params = sum(p.numel() for p in pols[a.decode[0]].vla.parameters())
    probe = pols[a.decode[0]].inputs(np.zeros((224, 224, 3), np.uint8), StandInEnv(cfg0, 0).task.instruction)
    L = probe["input_ids"].shape[1] + 256
    threads = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    out("# vector_decode: batched decode across environments (issues 16, 43)")
    out()
    out(f"- card: {card}; {os.cpu_count()} CPU cores; date (UTC): "
        f"{_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M')}; git {a.git or _git()}")
    out(f"- torch {torch.__version__} (CUDA {torch.version.cuda}), transformers {transformers.__version__}, "
        f"numpy {np.__version__}, python {platform.python_version()}; thread variables at start: "
        f"{', '.join(f'{k}={v}' for k, v in threads.items())} (workers: 1 where unset)")
    out(f"- policy: OpenVLA backend class around a random {len(lm.model.layers)}-layer decoder, hidden "
        f"{lm.config.hidden_size}, MLP {lm.config.intermediate_size}, vocab {lm.config.vocab_size}, {lm.dtype}; "
        f"{n_params / 1e9:.2f} B parameters with the stand-in vision; prefix {L} positions "
        f"(BOS + 256 patches + prompt); all {len(lm.model.layers)} layers' mlp.down_proj input captured "
        f"(built in {time.perf_counter() - t0:.1f} s)")
    out(f"- env: StandInEnv, {a.step_cost:.3f} s per step ({a.cost_mode}), {a.camera} px images; "
        f"{a.warmup} warm-up + {a.steps} timed steps per environment; {a.repeats} runs per (decode, N); "
        f"config: config.yaml + {json.dumps(OVERRIDES)} (capture.frames: {cfg0['capture']['frames']})")
    out(f"- command: `{' '.join(['python'] + sys.argv) if argv is None else 'vector_decode.main(' + repr(argv) + ')'}`")
    out()

    rows = []
    for d in a.decode:
        pol = pols[d]
        if not a.no_serial:
            run_serial(a, pol)                              # warm-up (graphs of batch 1)
            s = run_serial(a, pol)
            rows.append({"decode": d, "N": "serial", "rates": [s["rate"]]})
            out(f"{d} serial: {s['rate']:.2f} env-steps/s")
        for n in a.envs:
            runs = [run_vector(a, pol, n) for _ in range(a.repeats)]
            same_tok = all(all(np.array_equal(r["tokens"][w], runs[0]["tokens"][w]) for w in range(n))
                           for r in runs[1:])
            same_act = all(r["acts"] == runs[0]["acts"] for r in runs[1:])
            distinct = len({tuple(t) for w in range(n) for t in runs[0]["tokens"][w]})
            parts = {k: statistics.median(r["parts"][k] for r in runs) for k in runs[0]["parts"]
                     if all(k in r["parts"] for r in runs)}
            row = {"decode": d, "N": n, "rates": [r["rate"] for r in runs],
                   "batch_ms": statistics.median(r["batch_ms"] for r in runs),
                   "gap_ms": statistics.median(r["gap_ms"] for r in runs if r["gap_ms"] == r["gap_ms"]) if n else 0,
                   "parts": parts, "pickled": sum(r["pickled"] for r in runs),
                   "same_tokens": same_tok, "same_acts": same_act, "distinct": distinct,
                   "n_tokens": sum(len(runs[0]["tokens"][w]) for w in range(n))}
            rows.append(row)
            out(f"{d} N={n}: {', '.join(f'{x:.2f}' for x in row['rates'])} env-steps/s; batch {row['batch_ms']:.1f} ms, "
                f"between batches {row['gap_ms']:.1f} ms; tokens identical across runs: {same_tok}, "
                f"activations identical: {same_act}")
    checks = {} if a.no_crosscheck else {d: crosscheck(a, pols[d], max(a.envs)) for d in a.decode}
    out()
    out("## env-steps/s")
    out()
    out("| decode | N | env-steps/s (each run) | median | vs N = 1 | policy batch (ms, median) "
        "| between batches (ms, median) | greedy tokens per env identical across runs | captured activations identical "
        "| distinct 7-token actions / steps |")
    out("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    base = {}
    for r in rows:
        m = statistics.median(r["rates"])
        if r["N"] == 1:
            base[r["decode"]] = m
    summary = {}
    for r in rows:
        m = statistics.median(r["rates"])
        ratio = m / base[r["decode"]] if r["decode"] in base else float("nan")
        rates = ", ".join(f"{x:.2f}" for x in r["rates"])
        if r["N"] == "serial":
            out(f"| {r['decode']} | serial (rollout.envs: 1) | {rates} | {m:.2f} | {ratio:.2f}× | | | | | |")
            continue
        summary[f"{r['decode']}/{r['N']}"] = {"rate": m, "ratio": ratio, "same_tokens": r["same_tokens"],
                                              "batch_ms": r["batch_ms"], "gap_ms": r["gap_ms"],
                                              "parts_ms": r["parts"], "pickled": r["pickled"]}
        out(f"| {r['decode']} | {r['N']} | {rates} | {m:.2f} | {ratio:.2f}× | {r['batch_ms']:.1f} | "
            f"{r['gap_ms']:.1f} | {'yes' if r['same_tokens'] else 'NO'} ({a.repeats} runs) | "
            f"{'yes' if r['same_acts'] else 'no'} | {r['distinct']} / {r['n_tokens']} |")
    out()
    out("## Between batches, in parts (ms, median over the timed batches, median over the runs)")
    out()
    out("Of the worker whose request came last: `work` (reply to request) = `env` (env step, world state, "
        "records, frame JPEG) + `prepare` (rotation, JPEG, lanczos) + `encode` (centre crop + processor) + `pack` "
        "(request into shared memory); `transport` (its send to the last request in). Policy process: `unpack` (shared-memory views), "
        "`decode` (the batched act_encoded), `reply` (captured rows to the reply block, replies sent). "
        "Requests pickled instead: a worker's first request only, if 0 beyond the warm-up.")
    out()
    out("| decode | N | between batches | work | env | prepare | encode | pack | transport | unpack | decode "
        "| reply | timed requests pickled |")
    out("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        if r["N"] == "serial":
            continue
        p = r["parts"]
        out(f"| {r['decode']} | {r['N']} | " + " | ".join(_fmt(p.get(k[:-2])) for k in PROFILE_KEYS)
            + f" | {r['pickled']} |")
    out()
    out("## Acceptance (issue 43)")
    out()
    nmax = max(a.envs)
    verdict = {}
    for d in a.decode:
        k = f"{d}/{nmax}"
        if k in summary and d in base and 1 in a.envs:
            ok = summary[k]["ratio"] >= 5
            verdict[f"{d}: ratio"] = ok
            out(f"- {d}: env-steps/s at N = {nmax} / N = 1 = {summary[k]['ratio']:.2f}× at {a.step_cost:.3f} s a step "
                f"({summary[k]['rate']:.2f} / {base[d]:.2f}) → {'met' if ok else 'not met'} (≥ 5×)")
        if k in summary:
            budget = a.step_cost * 1e3 + a.gap_budget_ms
            ok = summary[k]["gap_ms"] <= budget
            verdict[f"{d}: gap"] = ok
            out(f"- {d}: time between batches at N = {nmax} = {summary[k]['gap_ms']:.1f} ms → "
                f"{'met' if ok else 'not met'} (≤ env step {a.step_cost * 1e3:.0f} ms + {a.gap_budget_ms:.0f} ms "
                f"= {budget:.0f} ms)")
        same = all(v["same_tokens"] for kk, v in summary.items() if kk.startswith(d + "/"))
        verdict[f"{d}: tokens"] = same and a.repeats >= 2
        out(f"- {d}: greedy tokens per environment identical between runs of the same N, every N: "
            f"{'met' if same and a.repeats >= 2 else 'not met'} ({a.repeats} runs per N)")
    for d, (k, n) in checks.items():
        out(f"- {d}, information: a batch of {n} stand-in images gives each row's single-row greedy tokens "
            f"for {k} / {n} rows")
    if device.type == "cuda":
        out(f"- peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**30:.1f} GiB")
    out()
    out("```json\n" + json.dumps({"summary": summary, "verdict": verdict}, indent=1) + "\n```")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text("\n".join(lines) + "\n")
    return {"summary": summary, "verdict": verdict, "lines": lines}


def _git() -> str:
    """The commit (and ``+dirty``) of the checkout, through the project's provenance helper."""
    try:
        from earlywarn import provenance
        g = provenance.git_state()
        return f"{(g.get('commit') or '?')[:10]}{'+dirty' if g.get('dirty') else ''}"
    except Exception as err:             # no git on the device machine: say so, do not fail
        return f"unknown ({type(err).__name__})"


if __name__ == "__main__":
    main()
