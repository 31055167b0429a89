"""Every-layer capture cost and the fast decode path, at OpenVLA-7B scale, on one GPU (issue 5).

Builds a random-weight decoder of Llama-2-7B's shape (32 layers, hidden 4096, MLP 11008,
vocab 32064, bf16; no download), a stand-in multimodal prefix (BOS, 256 random "patch"
embeddings, a random prompt; 1 + 256 + 19 = 276 positions by default) and times OpenVLA's
policy step: greedy decoding of 7 action tokens (prefill + 6 one-token passes with the KV
cache), the tokens brought to the host, and -- with capture on -- the project's own
:class:`earlywarn.policies.capture.ActivationCapture` (the class the rollout stage uses) collecting
every hooked layer's ``mlp.down_proj`` input into the episode's float16 array
(``collect(out=acts[t])``, as ``rollout.run_episode`` does). The fp16 write goes through the
rollout's writer (:class:`earlywarn.traces.writer.ShardWriter`: ``add_episode`` then ``finalize``,
which calls ``trace.write_shard``); its wall time is spread over the steps it wrote and added to
each step.

Two decoders run the same weights in the same process:

* eager: ``language_model.generate(inputs_embeds=..., max_new_tokens=7, do_sample=False)``
  (what OpenVLA's ``predict_action`` does, past the vision backbone);
* fast: :class:`earlywarn.policies.openvla.fastdecode.FastActionDecoder` (static KV cache + CUDA graphs).

Step times are CUDA-event times (the end event is recorded after the host has the tokens and
the activations, so host work is inside), medians over ``--steps`` steps after ``--warmup``
rounds; the configurations are interleaved round by round. Then ``--prompts`` random prompts
of random length are decoded by both paths with all-layer capture on, and tokens and captured
activations are compared.

Usage (GPU)::

    PYTHONPATH=src python benchmarks/capture_gpu.py --out benchmarks/results/capture_gpu.md

``--tiny`` builds a small model (CPU runs work too, without CUDA graphs) to check the script.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import statistics
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from earlywarn.policies.capture import ActivationCapture  # the class rollout.run_episode uses
from earlywarn.policies.openvla.fastdecode import FastActionDecoder, reproducible_attention
from earlywarn.traces import shard as trace
from earlywarn.traces.writer import ShardWriter

OPENVLA_4090_HZ = 6.0   # OpenVLA paper: ~6 Hz on one RTX 4090 (bf16, no quantisation)
N_ACTION = 7


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--layers", type=int, default=32)
    p.add_argument("--hidden", type=int, default=4096)
    p.add_argument("--mlp", type=int, default=11008)
    p.add_argument("--vocab", type=int, default=32064)
    p.add_argument("--heads", type=int, default=32)
    p.add_argument("--patches", type=int, default=256)
    p.add_argument("--prompt", type=int, default=19, help="prompt tokens after the patches (timed steps)")
    p.add_argument("--steps", type=int, default=50, help="timed steps per configuration (>= 50 for the record)")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--prompts", type=int, default=50, help="random prompts for the token comparison")
    p.add_argument("--capture", default="0,1,3,all", help="capture sizes to time, comma separated")
    p.add_argument("--variants", default="nolayout,norot",
                   help="extra fast-path variants timed with all-layer capture (nolayout: "
                        "exact_layout=False; norot: share_rotary=False); empty for none")
    p.add_argument("--episode-steps", type=int, default=300,
                   help="steps per episode for the writer cost (the timed steps' activations tiled)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tiny", action="store_true", help="small model, for checking the script (CPU ok)")
    p.add_argument("--device", default=None)
    p.add_argument("--blas", default=None, choices=["cublas", "cublaslt"],
                   help="torch.backends.cuda.preferred_blas_library for the whole run (both paths)")
    p.add_argument("--cublas-workspace-config", default=None,
                   help="set CUBLAS_WORKSPACE_CONFIG (e.g. :4096:8) before the first GPU matmul")
    p.add_argument("--out", default=None, help="write the markdown results here")
    a = p.parse_args(argv)
    if a.tiny:
        a.layers, a.hidden, a.mlp, a.vocab, a.heads, a.patches = 4, 64, 160, 512, 4, 16
    return a


# -- model and prefixes ---------------------------------------------------------------------
def build_model(a, device):
    from transformers import LlamaConfig, LlamaForCausalLM
    cfg = LlamaConfig(vocab_size=a.vocab, hidden_size=a.hidden, intermediate_size=a.mlp,
                      num_hidden_layers=a.layers, num_attention_heads=a.heads, num_key_value_heads=a.heads,
                      max_position_embeddings=2048, rms_norm_eps=1e-5, bos_token_id=1, eos_token_id=None,
                      pad_token_id=0, attn_implementation="sdpa", tie_word_embeddings=False)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    torch.manual_seed(a.seed)
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            lm = LlamaForCausalLM(cfg)
    finally:
        torch.set_default_dtype(old)
    lm.eval().requires_grad_(False)
    lm.generation_config.eos_token_id = None
    lm.generation_config.pad_token_id = 0
    return lm


def make_prefix(lm, gen, n_patches, n_prompt, device):
    """(1, 1 + n_patches + n_prompt, hidden): BOS, patch stand-ins, prompt (ending in 29871)."""
    V = lm.config.vocab_size
    ids = torch.randint(3, min(V, 32000), (1, n_prompt + 1), generator=gen)
    ids[0, 0] = 1
    if V > 29871:
        ids[0, -1] = 29871
    ids = ids.to(device)
    with torch.no_grad():
        emb = lm.get_input_embeddings()(ids)
        std = float(lm.get_input_embeddings().weight.float().std())
        patches = (torch.randn((1, n_patches, emb.shape[-1]), generator=gen) * std).to(device, emb.dtype)
        return torch.cat([emb[:, :1], patches, emb[:, 1:]], dim=1).contiguous()


# -- one policy step ------------------------------------------------------------------------
class Stepper:
    def __init__(self, lm, dec_by_name):
        self.lm = lm
        self.decs = dec_by_name

    def tokens(self, path, emb):
        if path == "eager":
            # the attention kernels the OpenVLA backend's eager decode allows (no cuDNN SDPA)
            mask = torch.ones(emb.shape[:2], dtype=torch.long, device=emb.device)
            with reproducible_attention():
                return self.lm.generate(inputs_embeds=emb, attention_mask=mask, max_new_tokens=N_ACTION,
                                        do_sample=False, pad_token_id=0)
        return self.decs[path].generate(emb)

    def step(self, path, emb, cap, acts_row):
        """Tokens to the host (as the policy does to de-tokenise), then capture.collect."""
        if cap is not None:
            cap.reset()
        with torch.no_grad():
            toks = self.tokens(path, emb).cpu().numpy()
        if cap is not None:
            cap.collect(out=acts_row)
        return toks


class Timer:
    def __init__(self, device):
        self.cuda = device.type == "cuda"

    def __call__(self, fn):
        if self.cuda:
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            torch.cuda.synchronize()
            w = time.perf_counter()
            s.record()
            r = fn()
            e.record()
            e.synchronize()
            return r, s.elapsed_time(e), (time.perf_counter() - w) * 1e3
        w = time.perf_counter()
        r = fn()
        ms = (time.perf_counter() - w) * 1e3
        return r, ms, ms


def capture_layers(spec, n_layers):
    if spec == "all":
        return list(range(n_layers))
    k = int(spec)
    if k == 0:
        return []
    if k == 1:
        return [n_layers // 2]
    return sorted({round(i * (n_layers - 1) / (k - 1)) for i in range(k)})


def writer_cost(acts, layers, tmp):
    """Wall ms to save these steps' activations through ShardWriter (add_episode + finalize)."""
    n = acts.shape[0]
    steps = {"episode_id": ["bench/e0"] * n, "t": np.arange(n, dtype=np.int32)}
    for c in trace.ACTION_COLS + trace.EXECUTED_COLS:
        steps[c] = np.zeros(n, np.float32)
    steps.update(reward=np.zeros(n, np.float32), done=np.zeros(n, bool))
    import pandas as pd

    from earlywarn.traces.synthetic import WORLD_SPEC, _world
    steps = pd.DataFrame(steps)
    row = {"episode_id": "bench/e0", "policy": "bench", "shift": "none", "strength": 0.0, "task_id": 0,
           "instruction": "bench", "seed": 0, "reset_id": 0, "success": True, "n_steps": n}
    tmp = Path(tempfile.mkdtemp(dir=tmp))
    w = ShardWriter(tmp / "shard", tmp / "partial", {"bench": 1}, layers, log=lambda s: None)
    t0 = time.perf_counter()
    w.add_episode(0, row, steps, acts, _world(n, True, None))
    w.finalize([0], {"policy": "bench", "site": "mlp.down_proj", "world": WORLD_SPEC})
    ms = (time.perf_counter() - t0) * 1e3
    sh = trace.read_shard(tmp / "shard", verify=True)
    for i, layer in enumerate(layers):
        if not np.array_equal(np.asarray(sh.activations(layer)), acts[:, i]):
            raise RuntimeError(f"writer round trip changed layer {layer}")
    return ms


def med(xs):
    return statistics.median(xs) if xs else float("nan")


# -- main -----------------------------------------------------------------------------------
def main(argv=None):
    a = parse_args(argv)
    if a.cublas_workspace_config is not None:
        import os
        os.environ["CUBLAS_WORKSPACE_CONFIG"] = a.cublas_workspace_config
    device = torch.device(a.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if a.blas is not None and device.type == "cuda":
        torch.backends.cuda.preferred_blas_library(a.blas)
    lines: list[str] = []

    def out(s=""):
        print(s, flush=True)
        lines.append(s)

    import transformers
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    t_build = time.perf_counter()
    lm = build_model(a, device)
    n_params = sum(p.numel() for p in lm.parameters())
    w_bytes = sum(p.numel() * p.element_size() for p in lm.parameters())
    t_build = time.perf_counter() - t_build
    layers_mod = lm.model.layers            # what find_decoder_layers returns for OpenVLA
    n_layers = len(layers_mod)
    d = layers_mod[0].mlp.down_proj.in_features
    L = 1 + a.patches + a.prompt
    max_prefix = L + 16

    decs = {"fast": FastActionDecoder(lm, N_ACTION, max_prefix_len=max_prefix)}
    variants = [v for v in a.variants.split(",") if v] if device.type == "cuda" else []
    for v in variants:
        if v == "nolayout":
            decs["fast-nolayout"] = FastActionDecoder(lm, N_ACTION, max_prefix_len=max_prefix, exact_layout=False)
        elif v == "norot":
            decs["fast-norot"] = FastActionDecoder(lm, N_ACTION, max_prefix_len=max_prefix, share_rotary=False)
        else:
            raise SystemExit(f"--variants: unknown {v!r} (allowed: nolayout, norot)")
    st = Stepper(lm, decs)
    timer = Timer(device)

    out(f"# capture_gpu: every-layer capture and the fast decode path at OpenVLA-7B scale")
    out()
    out(f"- card: {card}; date (UTC): {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M')}")
    out(f"- torch {torch.__version__} (CUDA {torch.version.cuda}), transformers {transformers.__version__}, "
        f"numpy {np.__version__}, python {platform.python_version()}")
    out(f"- model: random-weight Llama, {n_layers} layers, hidden {a.hidden}, MLP {a.mlp}, vocab {a.vocab}, "
        f"{lm.dtype}, SDPA attention; {n_params / 1e9:.2f} B parameters = {w_bytes / 1e9:.2f} GB "
        f"(built in {t_build:.1f} s)")
    out(f"- step: prefix of {L} positions (BOS + {a.patches} patch stand-ins + {a.prompt} prompt tokens), "
        f"{N_ACTION} greedy action tokens (prefill + {N_ACTION - 1} one-token passes, KV cache), tokens to host; "
        f"capture site mlp.down_proj input, d = {d}")
    out(f"- {a.steps} timed steps per configuration after {a.warmup} warm-up rounds, configurations "
        f"interleaved; CUDA-event times; writer cost = wall time of ShardWriter.add_episode + finalize "
        f"(trace.write_shard, sha256 of every file) for one {a.episode_steps}-step episode of the captured "
        f"float16 rows (the timed rows tiled), median of 3, divided by {a.episode_steps}")
    import os
    blas = torch.backends.cuda.preferred_blas_library() if device.type == "cuda" else "-"
    out(f"- CUBLAS_WORKSPACE_CONFIG={os.environ.get('CUBLAS_WORKSPACE_CONFIG', '(unset)')}, "
        f"preferred BLAS library {blas}")
    out(f"- command: `{' '.join(['python'] + sys.argv)}`")
    out()

    # memory floor reference
    if device.type == "cuda":
        x = torch.empty(int(1 << 30), dtype=torch.uint8, device=device)
        y = torch.empty_like(x)
        y.copy_(x)
        _, ms, _ = timer(lambda: [y.copy_(x) for _ in range(10)])
        bw = 2 * x.numel() * 10 / (ms / 1e3)
        del x, y
        out(f"- device-to-device copy: {bw / 1e12:.2f} TB/s (read + write); weight-read floor of one "
            f"pass {w_bytes / bw * 1e3:.1f} ms, of a {N_ACTION}-pass step {N_ACTION * w_bytes / bw * 1e3:.1f} ms")
        out()

    # -- timed steps --------------------------------------------------------------------
    gen = torch.Generator().manual_seed(a.seed + 1)
    pool = [make_prefix(lm, gen, a.patches, a.prompt, device) for _ in range(8)]
    specs = [s.strip() for s in a.capture.split(",") if s.strip()]
    configs = [("eager", s) for s in specs] + [("fast", s) for s in specs]
    configs += [(name, "all") for name in decs if name != "fast"]
    caps = {}
    for path, spec in configs:
        lay = capture_layers(spec, n_layers)
        caps[(path, spec)] = (lay, ActivationCapture(layers_mod, lay) if lay else None)
    times = {c: [] for c in configs}
    walls = {c: [] for c in configs}
    acts = {c: np.zeros((a.steps, len(caps[c][0]), d), np.float16) for c in configs}
    scratch = {c: np.zeros((len(caps[c][0]), d), np.float16) for c in configs}
    toks_seen = {c: [] for c in configs}
    t0 = time.perf_counter()
    for r in range(a.warmup + a.steps):
        emb = pool[r % len(pool)]
        for c in configs:
            lay, cap = caps[c]
            row = acts[c][r - a.warmup] if r >= a.warmup else scratch[c]
            if cap is not None:
                cap.__enter__()
            try:
                toks, ms, wall = timer(lambda: st.step(c[0], emb, cap, row))
            finally:
                if cap is not None:
                    cap.__exit__(None, None, None)
            if r >= a.warmup:
                times[c].append(ms)
                walls[c].append(wall)
                toks_seen[c].append(toks)
    out(f"(timed loop: {time.perf_counter() - t0:.1f} s)")
    out()

    tmp = Path(tempfile.mkdtemp(prefix="capture_gpu-"))
    wcost = {}
    n_ep = max(a.episode_steps, 1)
    for c in configs:
        ep = np.resize(acts[c], (n_ep,) + acts[c].shape[1:])      # the timed rows, tiled
        wcost[c] = med([writer_cost(ep, caps[c][0], tmp) for _ in range(3)]) / n_ep

    def total(c):
        return med(times[c]) + wcost[c]

    out("## Policy step with capture of k layers (eager = HF generate, as OpenVLA decodes)")
    out()
    for path in ["eager", "fast"]:
        base = (path, specs[0])
        out(f"### {path}")
        out()
        out("| layers captured | step median (ms) | p10..p90 (ms) | wall median (ms) | writer / step (ms) "
            "| step + writer (ms) | rate (Hz) | vs OpenVLA 4090 ≈ 6 Hz | ratio vs 0 layers |")
        out("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for spec in specs:
            c = (path, spec)
            ts = sorted(times[c])
            p10, p90 = ts[len(ts) // 10], ts[(9 * len(ts)) // 10 - 1 if len(ts) >= 10 else -1]
            hz = 1e3 / total(c)
            out(f"| {len(caps[c][0])} | {med(times[c]):.2f} | {p10:.2f}..{p90:.2f} | {med(walls[c]):.2f} | "
                f"{wcost[c]:.3f} | {total(c):.2f} | {hz:.2f} | {hz / OPENVLA_4090_HZ:.2f}× | "
                f"{total(c) / total(base):.4f} |")
        out()

    out("## Ratios: capture k layers / no capture (step + writer, medians, same run)")
    out()
    out("| path | " + " | ".join(f"k = {len(caps[('eager', s)][0])}" for s in specs) + " |")
    out("| --- |" + " --- |" * len(specs))
    ratio32 = {}
    for path in ["eager", "fast"]:
        base = total((path, specs[0]))
        rs = [total((path, s)) / base for s in specs]
        ratio32[path] = rs[-1]
        out(f"| {path} | " + " | ".join(f"{x:.4f}" for x in rs) + " |")
    out()

    out("## Fast path vs eager, all-layer capture on (same run, same weights)")
    out()
    e_all = total(("eager", "all"))
    out("| decoder | step + writer (ms) | rate (Hz) | speed-up vs eager |")
    out("| --- | --- | --- | --- |")
    for name in ["eager"] + list(decs):
        c = (name, "all")
        out(f"| {name} | {total(c):.2f} | {1e3 / total(c):.2f} | {e_all / total(c):.2f}× |")
    out()

    # -- where the time goes: single passes ---------------------------------------------
    try:
        out("## Single passes (no capture; medians of 20)")
        out()
        emb = pool[0]
        from transformers import DynamicCache

        def eager_prefill():
            with torch.no_grad():
                return lm(inputs_embeds=emb, use_cache=True, return_dict=True)

        pre = eager_prefill()
        pkv = pre.past_key_values
        nxt = pre.logits[:, -1].argmax(-1, keepdim=True)

        def eager_decode():
            c = DynamicCache.from_legacy_cache(pkv)
            with torch.no_grad():
                return lm(input_ids=nxt, past_key_values=c, use_cache=True,
                          cache_position=torch.arange(L, L + 1, device=device), return_dict=True).logits

        rows = [("eager prefill (forward only)", eager_prefill), ("eager one-token pass (forward only)", eager_decode)]
        for name, dec in decs.items():
            dec.generate(emb)
            if dec.use_cuda_graphs:
                gp, gd = dec._prefill_graph(L), dec._decode_graph(L)
                rows.append((f"{name} prefill graph replay", lambda gp=gp, dec=dec: dec._replay(gp)))
                rows.append((f"{name} one-token graph replay", lambda gd=gd, dec=dec: dec._replay(gd)))
        out("| pass | median (ms) |")
        out("| --- | --- |")
        for name, fn in rows:
            fn()
            ms = med([timer(fn)[1] for _ in range(20)])
            out(f"| {name} | {ms:.2f} |")
        out()
    except Exception:
        out("single-pass timing failed:\n```\n" + traceback.format_exc() + "```")

    # -- identical greedy tokens -----------------------------------------------------------
    out(f"## Identical greedy tokens: {a.prompts} random prompts, all-layer capture on in both paths")
    out()
    gen = torch.Generator().manual_seed(a.seed + 2)
    all_layers = list(range(n_layers))
    names = ["eager-repeat"] + list(decs)     # eager-repeat: a second eager run of the same prefix
    same = {name: 0 for name in names}
    same_acts = {name: 0 for name in names}
    maxdiff = {name: 0.0 for name in names}
    lengths = []
    with ActivationCapture(layers_mod, all_layers) as cap:
        for i in range(a.prompts):
            n_prompt = int(torch.randint(max(2, a.prompt - 6), a.prompt + 7, (1,), generator=gen))
            emb = make_prefix(lm, gen, a.patches, n_prompt, device)
            lengths.append(emb.shape[1])
            cap.reset()
            ref = st.tokens("eager", emb).cpu()
            ref_acts = cap.collect()
            if cap.passes != N_ACTION:
                raise RuntimeError(f"eager: {cap.passes} passes, expected {N_ACTION}")
            for name in names:
                cap.reset()
                got = st.tokens("eager" if name == "eager-repeat" else name, emb).cpu()
                got_acts = cap.collect()
                if cap.passes != N_ACTION:
                    raise RuntimeError(f"{name}: {cap.passes} passes, expected {N_ACTION}")
                same[name] += int(torch.equal(ref, got))
                same_acts[name] += int(np.array_equal(ref_acts, got_acts))
                maxdiff[name] = max(maxdiff[name], float(np.abs(ref_acts.astype(np.float32)
                                                                - got_acts.astype(np.float32)).max()))
    out(f"prefix lengths {min(lengths)}..{max(lengths)}")
    out()
    out("| decoder | prompts with identical 7 tokens | identical captured activations (all layers) "
        "| max abs activation difference | graphs captured |")
    out("| --- | --- | --- | --- | --- |")
    for name in names:
        dec = decs.get(name)
        out(f"| {name} | {same[name]} / {a.prompts} | {same_acts[name]} / {a.prompts} | {maxdiff[name]:.3g} "
            f"| {dec.n_captures if dec is not None else '-'} |")
    out()

    ok32 = ratio32["eager"] <= 1.05 and ratio32["fast"] <= 1.05
    speed = e_all / total(("fast", "all"))
    out("## Acceptance (issue 5)")
    out()
    out(f"- all-layer capture ratio ≤ 1.05: eager {ratio32['eager']:.4f}, fast {ratio32['fast']:.4f} → "
        f"{'met' if ok32 else 'NOT met'}")
    out(f"- fast ≥ 3× eager with all-layer capture: {speed:.2f}× → {'met' if speed >= 3 else 'NOT met'}")
    out(f"- identical greedy tokens over {a.prompts} prompts (fast): {same['fast']} / {a.prompts} → "
        f"{'met' if same['fast'] == a.prompts and a.prompts >= 50 else 'NOT met'}; eager against a second "
        f"eager run of the same prefixes: {same['eager-repeat']} / {a.prompts}")
    if device.type == "cuda":
        out(f"- peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**30:.1f} GiB")
    out()
    summary = {"ratio32": ratio32, "speedup": speed, "same_tokens": same, "prompts": a.prompts,
               "ms": {f"{p}/{s}": total((p, s)) for p, s in configs}}
    out("```json\n" + json.dumps(summary, indent=1) + "\n```")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text("\n".join(lines) + "\n")
    return summary


if __name__ == "__main__":
    main()
