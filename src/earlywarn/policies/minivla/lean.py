"""The mini-VLA's greedy 7-pass decode without ``LlamaForCausalLM.forward``'s machinery.

:meth:`MiniVLAModel.decode_prefix <earlywarn.policies.minivla.policy.MiniVLAModel.decode_prefix>`
runs each of the 7 passes through ``transformers`` (``LlamaForCausalLM.forward``: argument
resolution, a ``DynamicCache`` built from and turned back into legacy tuples, a 4-D causal mask
rebuilt every pass, rotary tables recomputed in every layer, output dataclasses, the LM head over
every prefix position). For the 1.5 M-parameter mini-VLA that framework work costs several
times the arithmetic (one CPU tensor operation costs 2-5 µs here, whatever its size).
:class:`LeanDecoder` computes the same thing from the same weights and modules, with a third of
the operations:

* the arithmetic of ``LlamaDecoderLayer`` / ``LlamaAttention`` (eager) / ``LlamaMLP`` /
  ``LlamaRMSNorm`` of transformers 4.40 (the pinned version), in the same order: RMSNorm in
  float32 (``torch.rms_norm``, whose CPU kernel is that same composite), rotary embedding of q and
  k, ``softmax(q kᵀ / √d + mask)`` in float32, the SiLU-gated MLP;
* ``mlp.down_proj`` is called as a module, so the forward pre-hooks of
  :class:`~earlywarn.policies.capture.ActivationCapture` fire on every pass with the same
  input (the final pass's is what the capture keeps);
* q, k and v of a layer come from ONE matrix product with the three weights stacked, and gate
  and up from another (:meth:`LeanDecoder.packed`; the stacked copies are rebuilt whenever a
  weight changes, checked by its storage and version counter at every call, so a model being
  trained is never decoded with stale weights); the rotary rotation is applied to q, k and v
  together, v with cos 1 and sin 0 (``v * 1 + roll(v) * 0 == v`` exactly), as ``x * cos +
  roll(x) * sin_signed`` with a signed sine table (``rotate_half(x) * sin == roll(x) * [-sin₁, sin₂]``
  exactly, negation being exact; not ``addcmul``, whose fused multiply-add rounds
  differently), so that k and v go into the cache in one write;
* a static KV cache: one preallocated ``(layers, 2, B, heads, L + 6, head_dim)`` buffer and its
  per-pass views, kept per batch shape (:meth:`LeanDecoder._workspace`) and written in place,
  instead of a cache object that concatenates;
* the C bindings (``torch.rms_norm``, ``torch.softmax``, ``silu``, ``torch.embedding``) rather
  than their Python wrappers in ``torch.nn.functional``;
* the rotary cos/sin of positions ``0 .. max_position_embeddings - 1`` computed ONCE by the
  layers' own ``rotary_emb`` module (its value at a position does not depend on the other
  positions) and sliced per pass;
* the additive causal/padding mask built once per call (only the prefix pass and left-padded
  rows need one), with transformers' fill value (``finfo.min``, so a fully padded row still has
  a finite softmax);
* the final norm and the LM head on the last position only (the only logits greedy decoding
  reads);
* Python's cyclic garbage collector paused during the call (nothing it makes is cyclic).

The token ids and the captured activations are bit-identical to the transformers path on
every input tested; the returned logits of a 1-row batch can differ in the last bits (the LM
head's matrix product has 1 row instead of the prefix's L; ``tests/policies/test_lean_decode.py``).
"""
from __future__ import annotations

import gc
import math
from typing import Optional

import torch
import torch.nn.functional as F

N_ACTION = 7


class paused_gc:
    """Context: Python's cyclic garbage collector off inside (restored on exit, nesting-safe).
    A policy step makes a few hundred short-lived tensor objects and no cycles; without the
    pause the collector runs every few steps and walks the whole heap of a rollout process."""

    def __enter__(self):
        self.was = gc.isenabled()
        gc.disable()
        return self

    def __exit__(self, *exc):
        if self.was:
            gc.enable()


class LeanDecoder:
    """Greedy decode of ``N_ACTION`` tokens over the last ``n_bins`` ids of the vocabulary, through
    the decoder layers of ``language_model`` (a transformers ``LlamaForCausalLM``)."""

    def __init__(self, language_model, n_bins: int):
        cfg = language_model.config
        self.lm = language_model
        self.n_bins = int(n_bins)
        self.heads = int(cfg.num_attention_heads)
        self.hidden = int(cfg.hidden_size)
        self.head_dim = self.hidden // self.heads
        if int(cfg.num_key_value_heads) != self.heads:
            raise ValueError("minivla: the lean decode supports num_key_value_heads == num_attention_heads only")
        if getattr(cfg, "pretraining_tp", 1) != 1:
            raise ValueError("minivla: the lean decode supports pretraining_tp == 1 only")
        layers = language_model.model.layers
        for layer in layers:
            if not isinstance(layer.mlp.act_fn, torch.nn.SiLU):
                raise ValueError(f"minivla: the lean decode supports SiLU MLPs only, not {type(layer.mlp.act_fn).__name__}")
        self.max_positions = int(cfg.max_position_embeddings)
        rot = layers[0].self_attn.rotary_emb
        for layer in layers:
            r = layer.self_attn.rotary_emb
            if type(r) is not type(rot) or not torch.equal(r.inv_freq, rot.inv_freq):
                raise ValueError("minivla: the lean decode needs the same rotary embedding in every layer")
        dtype = layers[0].self_attn.q_proj.weight.dtype
        with torch.no_grad():
            probe = torch.zeros((1, 1, 1, self.head_dim), dtype=dtype)
            cos, sin = rot(probe, torch.arange(self.max_positions)[None])    # the module's own values
        half = self.head_dim // 2
        cos, sin = cos[0], sin[0]                                           # (max_positions, head_dim)
        sin_signed = torch.cat([-sin[:, :half], sin[:, half:]], dim=-1)
        # rows q, k, v of one rotation: v gets cos 1 and sin 0 (v * 1 + roll(v) * 0 == v exactly)
        self.cos3 = torch.stack([cos, cos, torch.ones_like(cos)]).contiguous()        # (3, max, hd)
        self.sin3 = torch.stack([sin_signed, sin_signed, torch.zeros_like(sin)]).contiguous()
        self.half = half
        self.scale = torch.tensor(math.sqrt(self.head_dim), dtype=dtype)  # divides like the Python float
        self._key = None
        self._packed = None
        self._ws: dict = {}

    # ------------------------------------------------------------------------------------
    def _params(self):
        for layer in self.lm.model.layers:
            a, m = layer.self_attn, layer.mlp
            yield from (a.q_proj.weight, a.k_proj.weight, a.v_proj.weight, a.o_proj.weight,
                        m.gate_proj.weight, m.up_proj.weight, m.down_proj.weight, layer.input_layernorm.weight,
                        layer.post_attention_layernorm.weight)
            yield from (b for b in (a.q_proj.bias, a.k_proj.bias, a.v_proj.bias, a.o_proj.bias,
                                    m.gate_proj.bias, m.up_proj.bias) if b is not None)
        yield from (self.lm.model.norm.weight, self.lm.lm_head.weight, self.lm.model.embed_tokens.weight)

    def packed(self) -> list:
        """Per layer ``(w_qkv, b_qkv, w_o, b_o, w_gu, b_gu, w_in, eps_in, w_post, eps_post, down_proj)``:
        q, k, v weights stacked, gate and up stacked (biases likewise, or None). Rebuilt when any
        weight's storage or version changed."""
        key = tuple((p.data_ptr(), p._version) for p in self._params())
        if key != self._key:
            def stack(*ts):
                if all(t is None for t in ts):
                    return None
                if any(t is None for t in ts):
                    raise ValueError("minivla: the lean decode needs all or none of q/k/v (gate/up) to have a bias")
                return torch.cat([t.detach() for t in ts])

            out = []
            with torch.no_grad():
                for layer in self.lm.model.layers:
                    a, m = layer.self_attn, layer.mlp
                    n_in, n_post = layer.input_layernorm, layer.post_attention_layernorm
                    out.append((stack(a.q_proj.weight, a.k_proj.weight, a.v_proj.weight),
                                stack(a.q_proj.bias, a.k_proj.bias, a.v_proj.bias),
                                a.o_proj.weight.detach(), None if a.o_proj.bias is None else a.o_proj.bias.detach(),
                                stack(m.gate_proj.weight, m.up_proj.weight), stack(m.gate_proj.bias, m.up_proj.bias),
                                n_in.weight.detach(), float(n_in.variance_epsilon),
                                n_post.weight.detach(), float(n_post.variance_epsilon), m.down_proj))
            self._packed, self._key = out, key
            self._ws.clear()
        return self._packed

    def _workspace(self, B: int, L: int, dtype, device):
        """The static KV cache of a (B, L) prefix and, per pass, its views: per layer the slice
        written (``(2, B, heads, q_len, head_dim)``: k and v), the keys so far transposed and the
        values so far; the rotary cos/sin rows of the pass's positions; the prefix's causal mask.
        Kept across calls (a rollout decodes the same shapes every step; every read position is
        written first in each call)."""
        key = (B, L, dtype, device)
        ws = self._ws.get(key)
        if ws is None:
            if len(self._ws) >= 8:
                self._ws.clear()
            nl, nh, hd = len(self.lm.model.layers), self.heads, self.head_dim
            T = L + N_ACTION - 1
            kv = torch.empty((nl, 2, B, nh, T, hd), dtype=dtype, device=device)
            cos3, sin3 = self.cos3.to(device=device, dtype=dtype), self.sin3.to(device=device, dtype=dtype)
            passes, p = [], 0
            for step in range(N_ACTION):
                q_len = L if step == 0 else 1
                n = p + q_len
                views = [(kv[li, :, :, :, p:n], kv[li, 0, :, :, :n].transpose(2, 3), kv[li, 1, :, :, :n])
                         for li in range(nl)]
                passes.append((q_len, n, views, cos3[:, None, None, p:n], sin3[:, None, None, p:n]))
                p = n
            min_val = torch.finfo(dtype).min
            mask = torch.triu(torch.full((L, L), min_val, dtype=dtype, device=device), diagonal=1)[None, None]
            ws = self._ws[key] = (passes, mask, cos3, sin3)
        return ws

    def decode(self, x: torch.Tensor, attention_mask: Optional[torch.Tensor] = None,
               return_logits: bool = False):
        """The greedy 7-pass KV-cache decode after prefix embeddings ``x`` (B, L, H); the same
        contract as :meth:`MiniVLAModel.decode_prefix
        <earlywarn.policies.minivla.policy.MiniVLAModel.decode_prefix>` (``attention_mask``
        (B, L) 0/1 for left-padded rows, None when every position is real). Returns (B, 7)
        int64 ids [, (B, 7, V) float32 logits of the last position of each pass]. Python's
        cyclic garbage collector is paused meanwhile (the decode makes only acyclic objects)."""
        with paused_gc(), torch.inference_mode():
            return self._decode(x, attention_mask, return_logits)

    def _decode(self, x, attention_mask, return_logits):
        lm = self.lm
        packed = self.packed()
        emb = lm.model.embed_tokens.weight
        head, head_b = lm.lm_head.weight, lm.lm_head.bias
        final = lm.model.norm
        B, L, H = x.shape
        nh, hd = self.heads, self.head_dim
        T = L + N_ACTION - 1
        if T > self.max_positions:
            raise ValueError(f"minivla: a prefix of {L} positions + {N_ACTION - 1} action tokens exceeds "
                             f"max_position_embeddings {self.max_positions}")
        lo = head.shape[0] - self.n_bins
        dtype, dev = x.dtype, x.device
        passes, mask, cos3, sin3 = self._workspace(B, L, dtype, dev)
        pad_row = pos = None
        if attention_mask is not None:
            min_val = torch.finfo(dtype).min
            am = attention_mask.to(device=dev).long()
            pos = (am.cumsum(-1) - 1).clamp(min=0)                          # (B, L): batching.positions
            pad = am.eq(0)
            mask = mask.expand(B, 1, L, L).clone()                          # + the padding columns
            mask.masked_fill_(mask.eq(0.0) & pad[:, None, None, :], min_val)
            pad_row = torch.zeros((B, 1, 1, T), dtype=dtype, device=dev)    # later passes: padding columns
            pad_row[:, 0, 0, :L].masked_fill_(pad, min_val)
        scale = self.scale
        half = self.half
        # the C bindings themselves (F.rms_norm, F.softmax, F.silu are Python wrappers around them)
        linear, matmul, rms_norm, softmax, silu, f32 = F.linear, torch.matmul, torch.rms_norm, torch.softmax, \
            torch._C._nn.silu, torch.float32
        h = x
        toks, logits = [], []
        for step, (q_len, n, views, cos, sin) in enumerate(passes):
            if pos is not None:                                              # (3, B, 1, q_len, hd)
                cos, sin = cos3[:, pos].unsqueeze(2), sin3[:, pos].unsqueeze(2)
            amask = mask if step == 0 else (None if pad_row is None else pad_row[..., :n])
            for (w_qkv, b_qkv, w_o, b_o, w_gu, b_gu, w_in, eps_in, w_post, eps_post, down), (kv_new, k_t, v) in zip(packed, views):
                hs = rms_norm(h, (H,), w_in, eps_in)
                qkv = linear(hs, w_qkv, b_qkv).view(B, q_len, 3, nh, hd).permute(2, 0, 3, 1, 4)   # (3, B, heads, q_len, hd)
                qkv = qkv * cos + qkv.roll(half, -1) * sin                   # q*cos + rotate_half(q)*sin; v*1 + 0
                kv_new.copy_(qkv[1:])                                        # k and v into the static cache
                w = matmul(qkv[0], k_t).div_(scale)
                if amask is not None:
                    w = w + amask
                w = softmax(w, -1, dtype=f32)
                if w.dtype != dtype:
                    w = w.to(dtype)
                o = matmul(w, v)                                       # (B, heads, q_len, hd)
                o = (o if q_len == 1 else o.transpose(1, 2)).reshape(B, q_len, H)
                h = h + linear(o, w_o, b_o)
                hs = rms_norm(h, (H,), w_post, eps_post)
                g, u = linear(hs, w_gu, b_gu).chunk(2, dim=-1)
                h = h + down(silu(g) * u)                                  # capture hooks fire here
            lg = linear(rms_norm(h[:, -1], (H,), final.weight, final.variance_epsilon), head, head_b)
            if lg.dtype != torch.float32:
                lg = lg.float()
            nxt = lg[:, lo:].argmax(-1) + lo                                 # (B,)
            toks.append(nxt)
            if return_logits:
                logits.append(lg)
            h = torch.embedding(emb, nxt[:, None])
            if pos is not None:
                pos = pos[:, -1:] + 1
        ids = torch.stack(toks, 1)
        return (ids, torch.stack(logits, 1)) if return_logits else ids
