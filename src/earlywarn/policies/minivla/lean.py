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
  float32 (``F.rms_norm``, whose CPU kernel is that same composite), rotary embedding of q and
  k, ``softmax(q kᵀ / √d + mask)`` in float32, the SiLU-gated MLP;
* ``mlp.down_proj`` is called as a module, so the forward pre-hooks of
  :class:`~earlywarn.policies.capture.ActivationCapture` fire on every pass with the same
  input (the final pass's is what the capture keeps);
* q, k and v of a layer come from ONE matrix product with the three weights stacked, and gate
  and up from another (:meth:`LeanDecoder.packed`; the stacked copies are rebuilt whenever a
  weight changes, checked by its storage and version counter at every call, so a model being
  trained is never decoded with stale weights); the rotary rotation of q and k is one ``roll`` times a signed sine table
  (``rotate_half(x) * sin == roll(x) * [-sin₁, sin₂]`` exactly, negation being exact; not
  ``addcmul``, whose fused multiply-add rounds differently), applied to q, k and v together
  with cos 1 and sin 0 on v (``v * 1 + roll(v) * 0 == v`` exactly), so that k and v go into
  the cache in one write;
* a static KV cache: one preallocated ``(layers, 2, B, heads, L + 6, head_dim)`` buffer per
  call, written in place, instead of a cache object that concatenates;
* the rotary cos/sin of positions ``0 .. max_position_embeddings - 1`` computed ONCE by the
  layers' own ``rotary_emb`` module (its value at a position does not depend on the other
  positions) and sliced per pass;
* the additive causal/padding mask built once per call (only the prefix pass and left-padded
  rows need one), with transformers' fill value (``finfo.min``, so a fully padded row still has
  a finite softmax);
* the final norm and the LM head on the last position only (the only logits greedy decoding
  reads).

The token ids and the captured activations are bit-identical to the transformers path on
every input tested; the returned logits of a 1-row batch can differ in the last bits (the LM
head's matrix product has 1 row instead of the prefix's L; ``tests/policies/test_lean_decode.py``).
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F

N_ACTION = 7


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

    # ------------------------------------------------------------------------------------
    def _params(self):
        for layer in self.lm.model.layers:
            a, m = layer.self_attn, layer.mlp
            yield from (a.q_proj.weight, a.k_proj.weight, a.v_proj.weight, a.o_proj.weight,
                        m.gate_proj.weight, m.up_proj.weight, layer.input_layernorm.weight,
                        layer.post_attention_layernorm.weight)
        yield from (self.lm.model.norm.weight, self.lm.lm_head.weight, self.lm.model.embed_tokens.weight)

    def packed(self) -> list:
        """Per layer ``(w_qkv, b_qkv, w_o, b_o, w_gate_up, b_gate_up, input_norm, post_norm)``:
        the stacked weight copies, rebuilt when any weight's storage or version changed."""
        key = tuple((p.data_ptr(), p._version) for p in self._params())
        if key != self._key:
            def bias(*mods):
                bs = [m.bias for m in mods]
                if all(b is None for b in bs):
                    return None
                if any(b is None for b in bs):
                    raise ValueError("minivla: the lean decode needs all or none of q/k/v (gate/up) to have a bias")
                return torch.cat([b.detach() for b in bs])

            out = []
            with torch.no_grad():
                for layer in self.lm.model.layers:
                    a, m = layer.self_attn, layer.mlp
                    out.append((torch.cat([a.q_proj.weight, a.k_proj.weight, a.v_proj.weight]).detach(),
                                bias(a.q_proj, a.k_proj, a.v_proj),
                                a.o_proj.weight.detach(), None if a.o_proj.bias is None else a.o_proj.bias.detach(),
                                torch.cat([m.gate_proj.weight, m.up_proj.weight]).detach(),
                                bias(m.gate_proj, m.up_proj), layer.input_layernorm, layer.post_attention_layernorm))
            self._packed, self._key = out, key
        return self._packed

    def decode(self, x: torch.Tensor, attention_mask: Optional[torch.Tensor] = None,
               return_logits: bool = False):
        """The greedy 7-pass KV-cache decode after prefix embeddings ``x`` (B, L, H); the same
        contract as :meth:`MiniVLAModel.decode_prefix
        <earlywarn.policies.minivla.policy.MiniVLAModel.decode_prefix>` (``attention_mask``
        (B, L) 0/1 for left-padded rows, None when every position is real). Returns (B, 7)
        int64 ids [, (B, 7, V) float32 logits of the last position of each pass]."""
        with torch.inference_mode():
            return self._decode(x, attention_mask, return_logits)

    def _decode(self, x, attention_mask, return_logits):
        lm = self.lm
        layers = lm.model.layers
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
        min_val = torch.finfo(dtype).min
        # the prefix pass's additive mask: causal, plus the padding columns of left-padded rows
        mask = torch.triu(torch.full((L, L), min_val, dtype=dtype, device=dev), diagonal=1)[None, None]
        pad_row = pos = None
        if attention_mask is not None:
            am = attention_mask.to(device=dev).long()
            pos = (am.cumsum(-1) - 1).clamp(min=0)                          # (B, L): batching.positions
            pad = am.eq(0)
            mask = mask.expand(B, 1, L, L).clone()
            mask.masked_fill_(mask.eq(0.0) & pad[:, None, None, :], min_val)
            pad_row = torch.zeros((B, 1, 1, T), dtype=dtype, device=dev)    # later passes: padding columns
            pad_row[:, 0, 0, :L].masked_fill_(pad, min_val)
        kv = x.new_empty((len(layers), 2, B, nh, T, hd))
        caches = list(kv.unbind(0))                                         # per layer (2, B, nh, T, hd)
        h, p = x, 0
        toks, logits = [], []
        for step in range(N_ACTION):
            q_len = h.shape[1]
            n = p + q_len
            if pos is None:                                                  # every row at positions p..n-1
                cos, sin = self.cos3[:, None, None, p:n], self.sin3[:, None, None, p:n]
            else:                                                            # (3, B, 1, q_len, hd)
                cos, sin = self.cos3[:, pos].unsqueeze(2), self.sin3[:, pos].unsqueeze(2)
            amask = mask if step == 0 else (None if pad_row is None else pad_row[..., :n])
            for li, layer in enumerate(layers):
                w_qkv, b_qkv, w_o, b_o, w_gu, b_gu, n_in, n_post = packed[li]
                cache = caches[li]
                hs = F.rms_norm(h, (H,), n_in.weight, n_in.variance_epsilon)
                qkv = F.linear(hs, w_qkv, b_qkv).view(B, q_len, 3, nh, hd).permute(2, 0, 3, 1, 4)
                qkv = qkv * cos + qkv.roll(self.half, -1) * sin              # q, k: q*cos + rotate_half(q)*sin
                cache[:, :, :, p:n] = qkv[1:]                                # k and v into the static cache
                w = torch.matmul(qkv[0], cache[0, :, :, :n].transpose(2, 3)).div_(self.scale)
                if amask is not None:
                    w = w + amask
                w = F.softmax(w, dim=-1, dtype=torch.float32)
                if w.dtype != dtype:
                    w = w.to(dtype)
                o = torch.matmul(w, cache[1, :, :, :n])                     # (B, nh, q_len, hd)
                o = (o if q_len == 1 else o.transpose(1, 2)).reshape(B, q_len, H)
                h = h + F.linear(o, w_o, b_o)
                hs = F.rms_norm(h, (H,), n_post.weight, n_post.variance_epsilon)
                g, u = F.linear(hs, w_gu, b_gu).chunk(2, dim=-1)
                h = h + layer.mlp.down_proj(F.silu(g) * u)                   # capture hooks fire here
            lg = F.linear(F.rms_norm(h[:, -1], (H,), final.weight, final.variance_epsilon), head, head_b)
            if lg.dtype != torch.float32:
                lg = lg.float()
            nxt = lg[:, lo:].argmax(-1) + lo                                 # (B,)
            toks.append(nxt)
            if return_logits:
                logits.append(lg)
            h = F.embedding(nxt[:, None], emb)
            p = n
            if pos is not None:
                pos = pos[:, -1:] + 1
        ids = torch.stack(toks, 1)
        return (ids, torch.stack(logits, 1)) if return_logits else ids
