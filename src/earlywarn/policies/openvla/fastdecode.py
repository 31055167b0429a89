"""Fast greedy action decoding for OpenVLA's Llama decoder: static KV cache + CUDA graphs.

OpenVLA predicts one action as 7 greedy tokens: a prefill pass over the multimodal prefix
(BOS, 256 image-patch embeddings, the prompt) and 6 one-token passes with the KV cache. Eager
``generate`` spends most of a pass launching ~1,500 small kernels from Python: on one H100
(``benchmarks/results/capture_gpu.md``) an eager one-token pass of a 7B decoder took ~31 ms
against a weight-read floor of 4.5 ms, a graph replay of it 8.6 ms, and a whole action 223 ms
eager vs 65 ms here (3.43x with all-layer capture on; same tokens for 50 of 50 prompts).

:class:`FastActionDecoder` runs the same Hugging Face modules (transformers 4.40.1 Llama, SDPA
attention) with

* a static KV cache (:class:`_StaticKV`): one preallocated buffer per layer, written in place;
  the keys/values handed to attention have exactly the layout eager decoding gives them
  (prefill: the new states themselves; later passes: a contiguous ``(1, H, n, D)`` copy of the
  first ``n`` cache slots), so SDPA sees the inputs eager decoding gives it. On the CPU the
  tokens and captured activations are bit-for-bit the eager ones (tests). On an H100 they
  were not always while PyTorch was free to pick cuDNN attention, which is not bit-reproducible
  (two eager runs of the same prefix gave different tokens for 2 of 24 prompts). Decoding now
  runs under :func:`reproducible_attention` (flash / memory-efficient / math SDPA only); with
  that, eager vs eager, eager vs static cache and eager vs graphs were bit-identical on an H200
  (``benchmarks/results/decode_determinism.md``);
* one CUDA graph per prefix length for the prefill and one per absolute position for the
  one-token passes (captured lazily on first use, shared memory pool); the argmax runs inside
  the graph and feeds the next graph through a device buffer, so a whole action costs a single
  host synchronisation;
* the rotary ``(cos, sin)`` computed once per pass by the first layer's own rotary module and
  reused by the others (transformers 4.40.1 recomputes the same values in every layer;
  ``share_rotary=False`` turns this off).

Capture hooks keep firing. A graph replay runs no Python, so after every replay the decoder
calls the forward pre-hooks registered on ``layers[i].<site>`` (default ``mlp.down_proj``)
itself, with the tensor the graph has just written (a static buffer of the graph's pool).
:class:`earlywarn.policies.capture.ActivationCapture` keeps a reference to that tensor, exactly as in
eager mode, and reads it after ``generate``. Such a reference is valid until the next
``generate`` call. Hooks that return a value (that would modify the input) are refused; hooks
on other modules do not fire during replays (the decoder warns once when it sees some).

Without CUDA (or with ``use_cuda_graphs=False``) the same static-cache code runs eagerly; hooks
then fire in the ordinary way. That path is what the CPU tests check against ``generate``.

API (what ``earlywarn.policies.openvla.policy`` calls)::

    from earlywarn.policies.openvla.fastdecode import FastActionDecoder, prismatic_prefix_embeds
    dec = FastActionDecoder(vla.language_model, n_action_tokens=7, max_prefix_len=320)
    embeds = prismatic_prefix_embeds(vla, input_ids, pixel_values)   # (1, L, 4096), L <= 320
    tokens = dec.generate(embeds)                                    # (1, 7) int64, on device

* ``FastActionDecoder(language_model, n_action_tokens=7, max_prefix_len=320,
  use_cuda_graphs=None, exact_layout=True, site="mlp.down_proj", max_graphs=256,
  share_rotary=True, batch_size=1)``: ``use_cuda_graphs=None`` means on iff the model is on
  CUDA; the model must use SDPA attention (``ValueError`` otherwise). Building one allocates
  the static cache (2 x layers x (batch_size, kv_heads, max_prefix_len + n, head_dim) in the
  model's dtype).
* ``generate(inputs_embeds, attention_mask=None)``: ``(b, L, hidden)``, 1 <= b <= batch_size,
  one prefix length, no padding (the per-environment batched act of
  :class:`~earlywarn.policies.openvla.policy.OpenVLA` decodes rows of different lengths in
  separate calls); raises ``ValueError`` for other shapes or a prefix longer than
  ``max_prefix_len``. Rows b..batch_size-1 of the graphs are filled with copies of row 0, so
  a row's kernels do not depend on how many real rows a call has. The first call for a new
  prefix length / position captures its graphs (about two eager passes each); later calls
  replay them.
* ``n_captures`` (graphs captured so far), ``use_cuda_graphs``, ``share_rotary`` (whether
  the rotary sharing is active), ``max_prefix_len``.
* ``prismatic_prefix_embeds(vla, input_ids, pixel_values, patches=None)``: the multimodal
  prefix exactly as ``PrismaticForConditionalGeneration.forward`` builds it (``patches``: the
  projected patches of a batched vision pass, instead of ``pixel_values``).

Measured on one H100 (random Llama-2-7B-shaped weights): ``benchmarks/capture_gpu.py``,
results in ``benchmarks/results/capture_gpu.md``.
"""
from __future__ import annotations

import warnings
from collections import OrderedDict
from typing import Callable, Dict, List, Optional

import torch

from earlywarn.policies.capture import SITE, resolve_site

try:  # transformers 4.40.1 (the project's pin)
    from transformers.cache_utils import Cache, StaticCache
except ImportError:  # pragma: no cover - other stacks
    Cache = StaticCache = object  # type: ignore


# SDPA kernels allowed during a decode, in PyTorch's own priority order. cuDNN attention is
# left out: on an H200 (torch 2.11, CUDA 13.0) PyTorch picks it by default for these shapes and
# it is not bit-reproducible -- two eager decodes of the same prefix differed first at an
# attention output in 6 of 12 prefixes, while with flash, memory-efficient or math attention
# pinned all 12 were identical, eager vs eager, eager vs static cache and eager vs CUDA graphs
# (benchmarks/results/decode_determinism.md).
REPRODUCIBLE_SDPA_BACKENDS = ("FLASH_ATTENTION", "EFFICIENT_ATTENTION", "MATH")


def reproducible_attention():
    """Context manager: scaled-dot-product attention may use only the kernels named in
    :data:`REPRODUCIBLE_SDPA_BACKENDS` (never cuDNN's). Both OpenVLA decode paths run under it
    (``FastActionDecoder.generate`` and the eager ``generate`` of
    :class:`earlywarn.policies.openvla.policy.OpenVLA`), so they choose kernels the same way."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    return sdpa_kernel([getattr(SDPBackend, n) for n in REPRODUCIBLE_SDPA_BACKENDS])


class _StaticKV(StaticCache):  # type: ignore[misc, valid-type]
    """Preallocated per-layer K/V buffers of shape (B, H_kv, max_len, D).

    ``begin(start, end)`` sets the slots the next pass writes (Python ints, so a captured
    graph bakes them in). ``update`` returns what eager decoding's ``DynamicCache`` would
    return: the new states themselves on the first pass, else a contiguous copy of slots
    ``[0, end)`` (the same layout as eager's ``torch.cat``).

    It subclasses ``StaticCache`` only so that transformers 4.40.1's ``LlamaModel`` leaves it
    alone (no legacy-cache round trip); it shares none of its storage logic.
    """

    def __init__(self, n_layers: int, n_kv_heads: int, head_dim: int, max_len: int,
                 device, dtype, exact_layout: bool = True, batch_size: int = 1):
        Cache.__init__(self)
        shape = (int(batch_size), n_kv_heads, max_len, head_dim)
        self.key_cache = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(n_layers)]
        self.value_cache = [torch.zeros(shape, device=device, dtype=dtype) for _ in range(n_layers)]
        self.max_cache_len = max_len
        self.max_batch_size = int(batch_size)
        self.exact_layout = exact_layout
        self.start = 0
        self.end = 0

    def begin(self, start: int, end: int) -> None:
        if not 0 <= start < end <= self.max_cache_len:
            raise ValueError(f"fastdecode: cache slots [{start}, {end}) outside [0, {self.max_cache_len})")
        self.start, self.end = int(start), int(end)

    def update(self, key_states, value_states, layer_idx, cache_kwargs=None):
        s, e = self.start, self.end
        k, v = self.key_cache[layer_idx], self.value_cache[layer_idx]
        k[:, :, s:e].copy_(key_states)
        v[:, :, s:e].copy_(value_states)
        if s == 0:
            return key_states, value_states
        if self.exact_layout:
            return k[:, :, :e].contiguous(), v[:, :, :e].contiguous()
        return k[:, :, :e], v[:, :, :e]

    def get_seq_length(self, layer_idx: Optional[int] = 0) -> int:
        return self.start

    def get_max_length(self) -> Optional[int]:
        return self.max_cache_len


def _call_pre_hooks(module: torch.nn.Module, x: torch.Tensor) -> None:
    """Call ``module``'s forward pre-hooks as ``Module.__call__`` would, with input ``x``."""
    hooks = module._forward_pre_hooks
    if not hooks:
        return
    with_kwargs = getattr(module, "_forward_pre_hooks_with_kwargs", {})
    for hid, hook in list(hooks.items()):
        r = hook(module, (x,), {}) if hid in with_kwargs else hook(module, (x,))
        if r is not None:
            raise RuntimeError("fastdecode: a forward pre-hook on the capture site returned a value "
                               "(modified the input); CUDA-graph replay cannot apply it")


class _SharedRotary(torch.nn.Module):
    """Stands in for every layer's ``self_attn.rotary_emb`` during a fast pass: the first layer
    computes ``(cos, sin)`` with the original module, the others reuse that result (all
    layers' rotary modules are checked to be of one class with equal ``inv_freq``, so the
    reused tensors are bit for bit what each layer would have computed)."""

    def __init__(self, inner: torch.nn.Module):
        super().__init__()
        self.inner = inner
        self._key = None
        self._val = None

    def clear(self) -> None:
        self._key = self._val = None

    def forward(self, x, position_ids, *args, **kwargs):
        key = (id(position_ids), x.dtype, x.device, args, tuple(sorted(kwargs.items())))
        if self._key != key:
            self._val = self.inner(x, position_ids, *args, **kwargs)
            self._key = key
        return self._val


def _shared_rotary(layers) -> Optional[_SharedRotary]:
    """A :class:`_SharedRotary` if every layer has an equivalent ``self_attn.rotary_emb``."""
    mods = [getattr(getattr(layer, "self_attn", None), "rotary_emb", None) for layer in layers]
    if not mods or any(m is None for m in mods):
        return None
    first = mods[0]
    for m in mods[1:]:
        if type(m) is not type(first) or m.__dict__.get("scaling_factor") != first.__dict__.get("scaling_factor"):
            return None
        a, b = getattr(m, "inv_freq", None), getattr(first, "inv_freq", None)
        if a is None or b is None or a.shape != b.shape or not torch.equal(a, b):
            return None
    return _SharedRotary(first)


class _Graph:
    """One captured pass: the graph and, per layer, the site input it writes."""

    __slots__ = ("graph", "site_inputs")

    def __init__(self, graph, site_inputs: List[torch.Tensor]):
        self.graph = graph
        self.site_inputs = site_inputs


class FastActionDecoder:
    """Greedy decoding of ``n_action_tokens`` tokens after a prefix of input embeddings.

    Parameters
    ----------
    language_model : the ``LlamaForCausalLM`` (OpenVLA: ``vla.language_model``), SDPA attention.
    n_action_tokens : tokens per action (OpenVLA: 7).
    max_prefix_len : longest prefix (OpenVLA: 1 + 256 patches + prompt tokens) to support.
    use_cuda_graphs : None = on iff the model is on CUDA.
    exact_layout : hand attention the same K/V layout as eager decoding (a copy of the used
        cache slots per pass, ~0.1 ms on a 7B model) so tokens match eager bit for bit.
    site : capture site inside each decoder layer whose pre-hooks are re-fired after replays.
    share_rotary : compute the rotary ``(cos, sin)`` once per pass instead of once per layer
        (same values, ~6 fewer kernels per layer); off when the layers' rotary modules differ
        or do not exist (later transformers versions already share one).
    batch_size : rows B decoded together (one static cache of B rows; graphs of B rows).
        ``generate`` takes 1..B rows of ONE prefix length (no padding); rows past the given
        ones are filled with copies of row 0 and dropped from the result, so every call runs
        the same B-row kernels whatever the number of real rows.

    ``generate(inputs_embeds)`` with ``inputs_embeds`` of shape (b, L, hidden), b <= B, and the
    model's dtype returns (b, n_action_tokens) int64 token ids on the model's device, equal to
    ``language_model.generate(inputs_embeds=..., max_new_tokens=n, do_sample=False)`` (with no
    EOS stop: all n tokens are always produced).
    """

    def __init__(self, language_model: torch.nn.Module, n_action_tokens: int = 7,
                 max_prefix_len: int = 320, use_cuda_graphs: Optional[bool] = None,
                 exact_layout: bool = True, site: str = SITE, max_graphs: int = 256,
                 share_rotary: bool = True, batch_size: int = 1):
        cfg = language_model.config
        impl = getattr(cfg, "_attn_implementation", "sdpa")
        if impl != "sdpa":
            raise ValueError(f"fastdecode: needs attn_implementation='sdpa', the model uses {impl!r}")
        if n_action_tokens < 1 or max_prefix_len < 1 or batch_size < 1:
            raise ValueError("fastdecode: n_action_tokens, max_prefix_len and batch_size must be >= 1")
        self.batch_size = int(batch_size)
        self.lm = language_model
        self.n = int(n_action_tokens)
        self.max_prefix_len = int(max_prefix_len)
        self.max_len = self.max_prefix_len + self.n
        p = next(language_model.parameters())
        self.device, self.dtype = p.device, p.dtype
        if use_cuda_graphs is None:
            use_cuda_graphs = self.device.type == "cuda"
        if use_cuda_graphs and self.device.type != "cuda":
            raise ValueError("fastdecode: CUDA graphs need the model on a CUDA device")
        self.use_cuda_graphs = bool(use_cuda_graphs)
        layers = language_model.model.layers
        self.sites = [resolve_site(layer, site) for layer in layers]
        self._layers = layers
        self._rotary = _shared_rotary(layers) if share_rotary else None
        self.share_rotary = self._rotary is not None
        n_heads = cfg.num_attention_heads
        n_kv = cfg.num_key_value_heads or n_heads
        head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // n_heads
        self.cache = _StaticKV(len(layers), n_kv, head_dim, self.max_len, self.device, self.dtype,
                               exact_layout=exact_layout, batch_size=self.batch_size)
        # row b's token of absolute position q lives at tok[b, q]; graphs read and write it on device
        self.tok = torch.zeros((self.batch_size, self.max_len + 1), dtype=torch.long, device=self.device)
        self._pos = [torch.arange(q, q + 1, device=self.device) for q in range(self.max_len)]
        self._prefix_pos: Dict[int, torch.Tensor] = {}
        self._embeds: Dict[int, torch.Tensor] = {}
        self._prefill: "OrderedDict[int, _Graph]" = OrderedDict()
        self._decode: Dict[int, _Graph] = {}
        self.max_graphs = int(max_graphs)
        self._pool = None
        self._stream = None
        self._warned_hooks = False
        self.n_captures = 0

    # -- the passes (plain code: called eagerly, or captured once per shape) ----------------
    def _run(self, cache_position, *, inputs_embeds=None, input_ids=None):
        rot = self._rotary
        if rot is None:
            out = self.lm(input_ids=input_ids, inputs_embeds=inputs_embeds, past_key_values=self.cache,
                          use_cache=True, cache_position=cache_position, return_dict=True)
            return out.logits
        # swap the shared rotary in for this pass only: the model stays usable eagerly
        own = [layer.self_attn.rotary_emb for layer in self._layers]
        rot.clear()
        try:
            for layer in self._layers:
                layer.self_attn._modules["rotary_emb"] = rot
            out = self.lm(input_ids=input_ids, inputs_embeds=inputs_embeds, past_key_values=self.cache,
                          use_cache=True, cache_position=cache_position, return_dict=True)
        finally:
            for layer, m in zip(self._layers, own):
                layer.self_attn._modules["rotary_emb"] = m
            rot.clear()
        return out.logits

    def _prefill_pass(self, L: int) -> None:
        self.cache.begin(0, L)
        logits = self._run(self._prefix_pos[L], inputs_embeds=self._embeds[L])
        self.tok[:, L].copy_(logits[:, -1].argmax(-1))

    def _decode_pass(self, q: int) -> None:
        """The token at position q in, the token at q + 1 out."""
        self.cache.begin(q, q + 1)
        logits = self._run(self._pos[q], input_ids=self.tok[:, q:q + 1])
        self.tok[:, q + 1].copy_(logits[:, -1].argmax(-1))

    # -- graphs ---------------------------------------------------------------------------
    def _check_foreign_hooks(self) -> None:
        if self._warned_hooks:
            return
        sites = set(map(id, self.sites))
        for name, m in self.lm.named_modules():
            if id(m) in sites:
                continue
            if m._forward_pre_hooks or m._forward_hooks:
                warnings.warn(f"fastdecode: hooks on {name or 'the model'} do not fire during CUDA-graph "
                              "replays (only pre-hooks on the capture site are re-fired)", stacklevel=3)
                self._warned_hooks = True
                return

    def _capture(self, fn: Callable[[], None]) -> _Graph:
        """Warm ``fn`` up on a side stream, capture it, return the graph (not yet replayed)."""
        self._check_foreign_hooks()
        if self._stream is None:
            self._stream = torch.cuda.Stream(device=self.device)
            self._pool = torch.cuda.graph_pool_handle()
        saved = [m._forward_pre_hooks for m in self.sites]
        recorded: List[Optional[torch.Tensor]] = [None] * len(self.sites)

        def recorder(slot):
            def hook(module, args):
                recorded[slot] = args[0]
            return hook

        try:
            # warm-up: lazy library initialisation stays out of the capture; no user hooks fire
            for m in self.sites:
                m._forward_pre_hooks = OrderedDict()
            self._stream.wait_stream(torch.cuda.current_stream(self.device))
            with torch.cuda.stream(self._stream):
                fn()
            torch.cuda.current_stream(self.device).wait_stream(self._stream)
            for slot, m in enumerate(self.sites):
                m._forward_pre_hooks = OrderedDict([(-1 - slot, recorder(slot))])
            g = torch.cuda.CUDAGraph()
            with torch.cuda.graph(g, pool=self._pool, stream=self._stream):
                fn()
        finally:
            for m, h in zip(self.sites, saved):
                m._forward_pre_hooks = h
        if any(x is None for x in recorded):
            raise RuntimeError("fastdecode: a decoder layer's capture site was not reached during capture")
        self.n_captures += 1
        return _Graph(g, recorded)  # holding `recorded` keeps those buffers out of reuse

    def _replay(self, gr: _Graph) -> None:
        gr.graph.replay()
        for m, x in zip(self.sites, gr.site_inputs):
            _call_pre_hooks(m, x)

    def _prefill_graph(self, L: int) -> _Graph:
        gr = self._prefill.get(L)
        if gr is not None:
            self._prefill.move_to_end(L)
            return gr
        if len(self._prefill) >= self.max_graphs:  # least recently used prefix length goes
            self._prefill.popitem(last=False)
        gr = self._capture(lambda: self._prefill_pass(L))
        self._prefill[L] = gr
        return gr

    def _decode_graph(self, q: int) -> _Graph:
        gr = self._decode.get(q)
        if gr is None:
            gr = self._capture(lambda: self._decode_pass(q))
            self._decode[q] = gr
        return gr

    # -- public ---------------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, inputs_embeds: torch.Tensor, attention_mask: Optional[torch.Tensor] = None
                 ) -> torch.Tensor:
        """Greedy ids (b, n_action_tokens) int64 on the model's device.

        ``inputs_embeds``: (b, L, hidden) with 1 <= b <= batch_size and L <= max_prefix_len,
        every row a real prefix of length L. ``attention_mask``: None or all ones of shape
        (b, L) (no padding: rows of other lengths go to another call).
        """
        B = self.batch_size
        if inputs_embeds.dim() != 3 or not 1 <= inputs_embeds.shape[0] <= B:
            raise ValueError(f"fastdecode: inputs_embeds must be (b, L, hidden) with 1 <= b <= batch_size={B}, "
                             f"got {tuple(inputs_embeds.shape)}")
        b, L = int(inputs_embeds.shape[0]), int(inputs_embeds.shape[1])
        if not 1 <= L <= self.max_prefix_len:
            raise ValueError(f"fastdecode: prefix length {L} outside 1..max_prefix_len={self.max_prefix_len}")
        if attention_mask is not None:
            if tuple(attention_mask.shape) != (b, L) or not bool((attention_mask == 1).all()):
                raise ValueError(f"fastdecode: attention_mask must be all ones of shape ({b}, L) (no padding)")
        buf = self._embeds.get(L)
        if buf is None:
            buf = self._embeds[L] = torch.empty((B, L, inputs_embeds.shape[2]), device=self.device, dtype=self.dtype)
            self._prefix_pos[L] = torch.arange(L, device=self.device)
        buf[:b].copy_(inputs_embeds)
        if b < B:                       # filler rows: copies of row 0, never returned
            buf[b:].copy_(inputs_embeds[:1].expand(B - b, -1, -1))
        with reproducible_attention():  # graphs are captured here too: kernels are fixed at capture
            if not self.use_cuda_graphs:
                self._prefill_pass(L)
                for q in range(L, L + self.n - 1):
                    self._decode_pass(q)
            else:
                self._replay(self._prefill_graph(L))
                for q in range(L, L + self.n - 1):
                    self._replay(self._decode_graph(q))
        return self.tok[:b, L:L + self.n].clone()


def prismatic_prefix_embeds(vla: torch.nn.Module, input_ids: torch.Tensor,
                            pixel_values: Optional[torch.Tensor], patches: Optional[torch.Tensor] = None
                            ) -> torch.Tensor:
    """OpenVLA's multimodal prefix, built as ``PrismaticForConditionalGeneration.forward`` builds
    it: token embeddings with the projected patch features inserted after BOS.

    input_ids : (1, T) int64 (prompt incl. BOS and the trailing 29871 token OpenVLA appends).
    pixel_values : the processor's pixel values, in the vision backbone's dtype.
    patches : the projected patches ``vla.projector(vla.vision_backbone(pixel_values))``
        (1, n_patches, hidden), if already computed (a batched vision pass over several
        environments' images); ``pixel_values`` is then not read.
    Returns (1, T + n_patches, hidden) in the language model's dtype.
    """
    if patches is None:
        patches = vla.projector(vla.vision_backbone(pixel_values))
    emb = vla.get_input_embeddings()(input_ids)
    return torch.cat([emb[:, :1, :], patches, emb[:, 1:, :]], dim=1)
