"""Where do greedy decodes of the same prefix stop being bit-identical on a GPU? (issue 5)

``capture_gpu.py`` found that HF ``generate`` of a random-weight 7B Llama in bf16 on an H100
does not always give the same 7 tokens twice for the same prefix, and that the fast path
(:class:`earlywarn.policies.openvla.fastdecode.FastActionDecoder`) agrees with eager about as often as eager
agrees with itself. This script locates the first operation whose output differs.

For every setting -- ``default``; the SDPA backend pinned to ``math`` / ``efficient`` /
``flash`` / ``cudnn``; ``deterministic`` (``torch.use_deterministic_algorithms``);
``noreduced`` (no reduced-precision bf16 reductions in cuBLAS); ``cublaslt`` (cuBLASLt as the
preferred BLAS library) -- and every random prefix it runs

* ``eager`` twice, with a forward hook on every sub-module of the decoder that hashes the
  module's first input and its output on the device (an order-sensitive integer hash of the
  raw bits, so "same hash" means "same bits" up to hash collisions);
* ``fast-eager`` (the fast path's static-cache code without CUDA graphs, the same hooks);
* ``fast`` (CUDA graphs; only the capture-site pre-hooks fire, so only tokens and the
  ``mlp.down_proj`` inputs are compared),

and reports, against the first eager run: identical tokens, identical traces, and the first
module call whose output differs -- with whether its inputs were still identical there (then
that operation itself gave different bits for the same input bits).

Usage (GPU; about 20-40 s per setting for 12 prefixes is expected, not yet measured)::

    PYTHONPATH=src python benchmarks/decode_determinism.py --prompts 12 --out benchmarks/results/decode_determinism.md
    CUBLAS_WORKSPACE_CONFIG=:4096:8 PYTHONPATH=src python benchmarks/decode_determinism.py --settings default,deterministic

``--tiny`` runs a small model (CPU ok) to check the script.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import datetime as _dt
import importlib.util
import os
import platform
import re
import sys
import time
from pathlib import Path

import torch

from earlywarn.policies.openvla.fastdecode import FastActionDecoder

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("capture_gpu", HERE / "capture_gpu.py")
capture_gpu = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(capture_gpu)

N_ACTION = capture_gpu.N_ACTION
SETTINGS = ("default", "math", "efficient", "flash", "cudnn", "deterministic", "noreduced", "cublaslt")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--prompts", type=int, default=16)
    p.add_argument("--settings", default=",".join(SETTINGS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--unpinned", action="store_true",
                   help="let SDPA pick any kernel, cuDNN's included, as before the decoders pinned it "
                        "(earlywarn.policies.openvla.fastdecode.reproducible_attention); without this flag the decoders' "
                        "own pin overrides the SDPA-backend settings")
    a = p.parse_args(argv)
    # the model flags capture_gpu.build_model reads
    a.layers, a.hidden, a.mlp, a.vocab, a.heads, a.patches, a.prompt = 32, 4096, 11008, 32064, 32, 256, 19
    if a.tiny:
        a.layers, a.hidden, a.mlp, a.vocab, a.heads, a.patches = 4, 64, 160, 512, 4, 16
    return a


class Hasher:
    """Order-sensitive integer hash of a tensor's raw bits, computed on its device."""

    def __init__(self, device):
        self.device = device
        self.w = torch.empty(0, dtype=torch.int64, device=device)

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        flat = t.detach().reshape(-1)
        n = flat.numel()
        if self.w.numel() < n:
            g = torch.Generator().manual_seed(12345)
            self.w = torch.randint(1, 1 << 20, (max(n, 2 * self.w.numel()),), generator=g).to(self.device)
        if flat.dtype.is_floating_point:
            bits = flat.view({2: torch.int16, 4: torch.int32, 8: torch.int64}[flat.element_size()])
        else:
            bits = flat
        return (bits.to(torch.int64) * self.w[:n]).sum()


def _first_tensor(x):
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, (tuple, list)):
        for y in x:
            t = _first_tensor(y)
            if t is not None:
                return t
    if hasattr(x, "logits"):
        return x.logits
    return None


class Tracer:
    """Forward hooks on every sub-module: (name, hash(first input), hash(output)) per call."""

    def __init__(self, lm, hasher, skip=("rotary_emb",)):
        self.rows = []
        self.handles = []
        for name, m in lm.named_modules():
            if not name or isinstance(m, torch.nn.ModuleList) or any(s in name for s in skip):
                continue
            self.handles.append(m.register_forward_hook(self._hook(name, hasher), with_kwargs=True))

    def _hook(self, name, hasher):
        def hook(module, args, kwargs, output):
            x = _first_tensor(args) if args else _first_tensor(list(kwargs.values()))
            y = _first_tensor(output)
            if y is None:
                return
            hx = hasher(x) if x is not None else torch.zeros((), dtype=torch.int64, device=y.device)
            self.rows.append((name, hx, hasher(y)))
        return hook

    def take(self):
        rows, self.rows = self.rows, []
        if not rows:
            return [], None
        hs = torch.stack([torch.stack([a, b]) for _, a, b in rows]).cpu()
        return [r[0] for r in rows], hs

    def remove(self):
        for h in self.handles:
            h.remove()


class SiteHashes:
    """Pre-hooks on each layer's mlp.down_proj (the capture site; re-fired after graph replays)."""

    def __init__(self, layers, hasher):
        self.rows = []
        self.handles = [layer.mlp.down_proj.register_forward_pre_hook(
            lambda m, args: self.rows.append(hasher(args[0]))) for layer in layers]

    def take(self):
        rows, self.rows = self.rows, []
        return torch.stack(rows).cpu() if rows else None

    def remove(self):
        for h in self.handles:
            h.remove()


def backend_ctx(setting):
    if setting in ("math", "efficient", "flash", "cudnn"):
        from torch.nn.attention import SDPBackend, sdpa_kernel
        b = {"math": SDPBackend.MATH, "efficient": SDPBackend.EFFICIENT_ATTENTION,
             "flash": SDPBackend.FLASH_ATTENTION, "cudnn": SDPBackend.CUDNN_ATTENTION}[setting]
        return sdpa_kernel([b])
    return contextlib.nullcontext()


def eager_tokens(lm, emb):
    """The eager decode exactly as capture_gpu times it (HF generate), tokens on the host."""
    return capture_gpu.Stepper(lm, {}).tokens("eager", emb).cpu()


def first_diff(names, ref, got):
    """(index, name, inputs_equal) of the first call whose output hash differs, or None.
    ``ref``/``got``: (calls, 2) hashes of the same call sequence ``names``."""
    d = (ref[:, 1] != got[:, 1]).nonzero()
    if d.numel() == 0:
        return None
    i = int(d[0])
    return (i, names[i], bool(ref[i, 0] == got[i, 0]))


def pattern(name):
    return re.sub(r"layers\.\d+\.", "layers.N.", name)


def run_setting(lm, setting, prompts, hasher, out):
    layers = lm.model.layers
    cuda = hasher.device.type == "cuda"
    prev_reduced = torch.backends.cuda.matmul.allow_bf16_reduced_precision_reduction
    prev_blas = torch.backends.cuda.preferred_blas_library() if cuda else None
    if setting == "deterministic":
        torch.use_deterministic_algorithms(True, warn_only=True)
    if setting == "noreduced":   # no reduced-precision (bf16) split-K reductions in cuBLAS
        torch.backends.cuda.matmul.allow_bf16_reduced_precision_reduction = False
    if setting == "cublaslt" and cuda:
        torch.backends.cuda.preferred_blas_library("cublaslt")
    res = {k: collections.Counter() for k in ("eager-repeat", "fast-eager", "fast")}
    same_tok = collections.Counter()
    same_trace = collections.Counter()
    t0 = time.perf_counter()
    try:
        with backend_ctx(setting), torch.no_grad():
            max_prefix = max(e.shape[1] for e in prompts) + 8
            fast_eager = FastActionDecoder(lm, N_ACTION, max_prefix_len=max_prefix, use_cuda_graphs=False,
                                           share_rotary=False)
            fast = FastActionDecoder(lm, N_ACTION, max_prefix_len=max_prefix) if cuda else None
            for emb in prompts:
                tr = Tracer(lm, hasher)
                try:
                    ref_tok = eager_tokens(lm, emb)
                    names, ref = tr.take()
                    rep_tok = eager_tokens(lm, emb)
                    _, rep = tr.take()
                    fe_tok = fast_eager.generate(emb).cpu()
                    fe_names, fe = tr.take()
                finally:
                    tr.remove()
                for key, tok, tr_names, h in (("eager-repeat", rep_tok, names, rep), ("fast-eager", fe_tok, fe_names, fe)):
                    same_tok[key] += int(torch.equal(ref_tok, tok))
                    if tr_names != names:
                        res[key]["different call sequence"] += 1
                        continue
                    fd = first_diff(names, ref, h)
                    same_trace[key] += int(fd is None)
                    if fd is not None:
                        i, nm, eq_in = fd
                        res[key][f"{pattern(nm)} ({'same' if eq_in else 'different'} input)"] += 1
                if fast is not None:
                    # site hashes of eager vs graph replays (pre-hooks on down_proj fire in both)
                    sh = SiteHashes(layers, hasher)
                    try:
                        eager_tokens(lm, emb)
                        ref_sites = sh.take()
                        f_tok = fast.generate(emb).cpu()
                        f_sites = sh.take()
                    finally:
                        sh.remove()
                    same_tok["fast"] += int(torch.equal(ref_tok, f_tok))
                    if f_sites is None or f_sites.shape != ref_sites.shape:
                        res["fast"]["different number of site calls"] += 1
                    else:
                        d = (f_sites != ref_sites).nonzero()
                        same_trace["fast"] += int(d.numel() == 0)
                        if d.numel():
                            j = int(d[0])
                            res["fast"][f"pass {j // len(layers)} layer {j % len(layers)} down_proj input"] += 1
    except Exception as e:  # a pinned backend may not support these shapes
        out(f"### {setting}: failed: {type(e).__name__}: {str(e).splitlines()[0][:300]}")
        out()
        return
    finally:
        if setting == "deterministic":
            torch.use_deterministic_algorithms(False)
        torch.backends.cuda.matmul.allow_bf16_reduced_precision_reduction = prev_reduced
        if cuda:
            torch.backends.cuda.preferred_blas_library(prev_blas)
    n = len(prompts)
    out(f"### {setting} ({time.perf_counter() - t0:.0f} s)")
    out()
    out("| vs first eager run | identical 7 tokens | identical trace | first differing call (count) |")
    out("| --- | --- | --- | --- |")
    for key in ("eager-repeat", "fast-eager", "fast"):
        if key == "fast" and not cuda:
            continue
        firsts = "; ".join(f"{k}: {v}" for k, v in res[key].most_common(6)) or "-"
        out(f"| {key} | {same_tok[key]} / {n} | {same_trace[key]} / {n} | {firsts} |")
    out()


def main(argv=None):
    a = parse_args(argv)
    if a.unpinned:
        import earlywarn.policies.openvla.fastdecode as fastdecode
        fastdecode.reproducible_attention = capture_gpu.reproducible_attention = contextlib.nullcontext
    settings = [s for s in a.settings.split(",") if s]
    bad = [s for s in settings if s not in SETTINGS]
    if bad:
        raise SystemExit(f"--settings: unknown {bad[0]!r} (allowed: {', '.join(SETTINGS)})")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    lines = []

    def out(s=""):
        print(s, flush=True)
        lines.append(s)

    import transformers
    lm = capture_gpu.build_model(a, device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    out("# decode_determinism: first operation whose bits differ between greedy decodes")
    out()
    out(f"- card: {card}; date (UTC): {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M')}")
    out(f"- torch {torch.__version__} (CUDA {torch.version.cuda}), transformers {transformers.__version__}, "
        f"python {platform.python_version()}; CUBLAS_WORKSPACE_CONFIG="
        f"{os.environ.get('CUBLAS_WORKSPACE_CONFIG', '(unset)')}; decoders' SDPA pin "
        f"{'off (--unpinned)' if a.unpinned else 'on (flash / efficient / math)'}")
    out(f"- model: random Llama {a.layers} layers, hidden {a.hidden}, MLP {a.mlp}, vocab {a.vocab}, {lm.dtype}, SDPA")
    out(f"- {a.prompts} random prefixes of 1 + {a.patches} patches + 13..25 prompt tokens; command "
        f"`{' '.join(['python'] + sys.argv)}`")
    out()
    gen = torch.Generator().manual_seed(a.seed + 2)
    prompts = []
    for _ in range(a.prompts):
        n_prompt = int(torch.randint(max(2, a.prompt - 6), a.prompt + 7, (1,), generator=gen))
        prompts.append(capture_gpu.make_prefix(lm, gen, a.patches, n_prompt, device))
    hasher = Hasher(device)
    for s in settings:
        run_setting(lm, s, prompts, hasher, out)
        if a.out:  # after every setting, so a run cut short keeps what it measured
            Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
