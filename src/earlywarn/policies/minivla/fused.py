"""The mini-VLA's greedy 7-pass decode, fused: fewer tensor operations per pass.

For the 1.5 M-parameter mini-VLA a CPU tensor operation costs a few µs whatever its size, so the
decode's time is the number of operations it issues and the weights it streams
(``benchmarks/results/floors.md``). :class:`FusedDecoder` computes what ``LlamaForCausalLM``
computes (transformers 4.40's Llama: RMSNorm, rotary attention in float32, the SiLU-gated MLP)
from the same weights, in algebraically equal but cheaper steps; its results agree with the
transformers path (:meth:`MiniVLAModel.decode_prefix
<earlywarn.policies.minivla.policy.MiniVLAModel.decode_prefix>`, kept as the reference) to
float32 rounding, not bit for bit:

* **RMSNorm folded into the next product.** ``rms_norm(h) · w @ Wᵀ = (r · h) @ (√H · w ∘ W)ᵀ``
  with ``r = rsqrt(Σ h² + H · eps)``: the norm weight and √H are multiplied into a copy of the
  following weight matrix once; per pass a norm is a batched dot product with the eps added
  (``baddbmm``), an in-place rsqrt and a row scaling.
* **q, k and v from one product, gate and up from another** (the weights stacked, transposed for
  ``x @ W``); the residual adds are fused into the output products (``addmm_`` on a static
  hidden-state buffer).
* **The rotary rotation written straight into the static KV cache**: on each half of every
  head, ``x₁ · cos − x₂ · sin`` and ``x₂ · cos + x₁ · sin`` (four operations over q, k and v at
  once; v with cos 1 and sin 0; the attention scale ``1/√head_dim`` folded into q's rows). The
  cache ``(layers, 3, B, heads, T, head_dim)`` keeps q beside k and v so that one write fills
  all three.
* **Attention** by ``scaled_dot_product_attention`` on views of the cache (causal for the
  prefix; an additive mask with transformers' fill value only where rows are left-padded).
* **The first layer of a one-token pass looks its q/k/v up**: its input there is the previous
  token's embedding alone, so the normed product of each of the ``n_bins`` action ids is computed
  once (as a pass computes it) and gathered.
* **The prefix pass's last layer carries only the last position past attention** (k and v are
  still written for every position): nothing but the LM head reads that layer's other outputs.
  ``mlp.down_proj``'s pre-hooks therefore see ``(B, 1, intermediate)`` on the prefix pass of
  the last layer and ``(B, L, intermediate)`` on the other layers' prefix passes; the final pass,
  the one :class:`~earlywarn.policies.capture.ActivationCapture` keeps, is ``(B, 1, intermediate)``
  on every layer as before.
* **Capture hooks called by hand**: ``mlp.down_proj``'s forward pre-hooks are called on every
  pass with the product's input, shaped ``(B, q_len, intermediate)`` as ``Module.__call__``
  passes it (a hook that returns a value replaces the input, as there); the module itself is
  called instead when it has forward hooks or global hooks are set.
* **The LM head on the last position and on the ``n_bins`` action ids only** when logits are
  not asked for, without the final norm (without a head bias the norm scales the logits by a
  positive number, which does not move the arg-max).
* The rotary cos/sin of every position from the layers' own ``rotary_emb`` once; the folded
  weights rebuilt whenever a weight's storage or version counter changes (a model being
  trained is never decoded with stale weights); the cache, the buffers and every per-pass view
  of them kept per batch shape; Python's cyclic garbage collector paused.

What changes against the transformers path is the rounding of float32 sums and products: an
arg-max token can differ only where two action logits are within rounding of each other, and a
captured activation (stored as float16) only where its value lies at a float16 rounding
boundary (``tests/policies/test_fused_decode.py``; on real rollouts
``benchmarks/decode_identity.py``, ``benchmarks/results/rollout.md``).
"""
from __future__ import annotations

import gc
import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch.nn.modules import module as M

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


def _plain_pre_hooks(module) -> Optional[list]:
    """``module``'s forward pre-hooks as ``(hook, with_kwargs)`` pairs when calling them by hand is
    what ``Module.__call__`` would do (no forward hooks, no global hooks); None otherwise."""
    if module._forward_hooks or M._global_forward_hooks or M._global_forward_pre_hooks \
            or getattr(M, "_global_backward_hooks", None) or module._backward_hooks:
        return None
    kw = getattr(module, "_forward_pre_hooks_with_kwargs", {})
    return [(h, hid in kw) for hid, h in module._forward_pre_hooks.items()]


class FusedDecoder:
    """Greedy decode of ``N_ACTION`` tokens over the last ``n_bins`` ids of the vocabulary, through
    the decoder layers of ``language_model`` (a transformers ``LlamaForCausalLM``, float32)."""

    def __init__(self, language_model, n_bins: int):
        cfg = language_model.config
        self.lm = language_model
        self.n_bins = int(n_bins)
        self.heads = int(cfg.num_attention_heads)
        self.hidden = int(cfg.hidden_size)
        self.head_dim = self.hidden // self.heads
        if int(cfg.num_key_value_heads) != self.heads:
            raise ValueError("minivla: the fused decode supports num_key_value_heads == num_attention_heads only")
        if getattr(cfg, "pretraining_tp", 1) != 1:
            raise ValueError("minivla: the fused decode supports pretraining_tp == 1 only")
        if self.head_dim % 2 or self.head_dim * self.heads != self.hidden:
            raise ValueError("minivla: the fused decode needs hidden = heads x an even head_dim")
        layers = language_model.model.layers
        for layer in layers:
            if not isinstance(layer.mlp.act_fn, torch.nn.SiLU):
                raise ValueError(f"minivla: the fused decode supports SiLU MLPs only, not {type(layer.mlp.act_fn).__name__}")
        if language_model.lm_head.weight.dtype != torch.float32:
            raise ValueError("minivla: the fused decode runs float32 models only")
        self.max_positions = int(cfg.max_position_embeddings)
        rot = layers[0].self_attn.rotary_emb
        for layer in layers:
            r = layer.self_attn.rotary_emb
            if type(r) is not type(rot) or not torch.equal(r.inv_freq, rot.inv_freq):
                raise ValueError("minivla: the fused decode needs the same rotary embedding in every layer")
        with torch.no_grad():
            probe = torch.zeros((1, 1, 1, self.head_dim))
            cos, sin = rot(probe, torch.arange(self.max_positions)[None])    # the module's own values
        cos, sin = cos[0].float(), sin[0].float()                            # (max_positions, head_dim)
        nh, hd = self.heads, self.head_dim
        half = hd // 2
        if not (torch.equal(cos[:, :half], cos[:, half:]) and torch.equal(sin[:, :half], sin[:, half:])):
            raise ValueError("minivla: the fused decode needs the rotary tables' two halves equal (Llama's rotate_half)")
        sc = 1.0 / math.sqrt(hd)
        # per position, over the (3, heads) blocks of [q | k | v]: q's rows carry the attention
        # scale, v's are the identity (cos 1, sin 0). (max_positions, 3, heads, hd)
        c, s_ = cos[:, None, None, :], sin[:, None, None, :]
        self.cos3 = torch.cat([c * sc, c, torch.ones_like(c)], dim=1).expand(-1, 3, nh, -1).contiguous()
        self.sin3 = torch.cat([s_ * sc, s_, torch.zeros_like(s_)], dim=1).expand(-1, 3, nh, -1).contiguous()
        self.cos3, self.sin3 = self.cos3[..., :half].contiguous(), self.sin3[..., :half].contiguous()   # halves equal
        self.half = half
        self._params = self._param_refs()
        self._key = None
        self._packed = None
        self._ws: dict = {}

    # ------------------------------------------------------------------------------------
    def _param_refs(self) -> list:
        """The ``_parameters`` dicts and names of every weight the decode reads (looked up at each
        call, so a replaced parameter is seen too)."""
        out = []
        for layer in self.lm.model.layers:
            a, m = layer.self_attn, layer.mlp
            for mod in (a.q_proj, a.k_proj, a.v_proj, a.o_proj, m.gate_proj, m.up_proj, m.down_proj):
                out += [(mod._parameters, "weight"), (mod._parameters, "bias")]
            out += [(layer.input_layernorm._parameters, "weight"), (layer.post_attention_layernorm._parameters, "weight")]
        out += [(self.lm.model.norm._parameters, "weight"), (self.lm.lm_head._parameters, "weight"),
                (self.lm.lm_head._parameters, "bias"), (self.lm.model.embed_tokens._parameters, "weight")]
        return out

    def _state(self) -> list:
        out = []
        for d, k in self._params:
            p = d.get(k)
            out.append(None if p is None else (p.data_ptr(), p._version))
        return out

    def packed(self):
        """The folded weight copies, rebuilt when any weight's storage or version changed:
        per layer ``(W_qkv (H, 3H), b_qkv, W_o (H, H), b_o, W_gu (H, 2I), b_gu, W_down (I, H), b_down,
        H·eps of the two norms, down_proj)`` (weights transposed for ``x @ W``, norm weights and √H
        folded in), then the final norm's H·eps, the head over all ids and over the action ids
        (bias or None each), the action ids' embeddings, the first layer's q/k/v product of each
        action id, and the first action id."""
        key = self._state()
        if key == self._key:
            return self._packed
        H = self.hidden
        rt = math.sqrt(H)

        def det(t):
            return None if t is None else t.detach().float()

        layers = []
        with torch.no_grad():
            for layer in self.lm.model.layers:
                a, m = layer.self_attn, layer.mlp
                n_in, n_post = layer.input_layernorm, layer.post_attention_layernorm
                wq, wk, wv = det(a.q_proj.weight), det(a.k_proj.weight), det(a.v_proj.weight)
                bs = [det(a.q_proj.bias), det(a.k_proj.bias), det(a.v_proj.bias)]
                if any(b is None for b in bs) and not all(b is None for b in bs):
                    raise ValueError("minivla: the fused decode needs all or none of q/k/v to have a bias")
                g_in = det(n_in.weight) * rt
                w3, b3 = torch.cat([wq, wk, wv]), (None if bs[0] is None else torch.cat(bs))       # (3H, H)
                gb = [det(m.gate_proj.bias), det(m.up_proj.bias)]
                if any(b is None for b in gb) and not all(b is None for b in gb):
                    raise ValueError("minivla: the fused decode needs both or neither of gate/up to have a bias")
                wgu = torch.cat([det(m.gate_proj.weight), det(m.up_proj.weight)])                      # (2I, H)
                g_post = det(n_post.weight) * rt
                layers.append((
                    (w3 * g_in).t().contiguous(), b3,
                    det(a.o_proj.weight).t().contiguous(), det(a.o_proj.bias),
                    (wgu * g_post).t().contiguous(), None if gb[0] is None else torch.cat(gb),
                    det(m.down_proj.weight).t().contiguous(), det(m.down_proj.bias),
                    torch.full((1, 1, 1), float(n_in.variance_epsilon) * H),
                    torch.full((1, 1, 1), float(n_post.variance_epsilon) * H), m.down_proj))
            final = self.lm.model.norm
            head = det(self.lm.lm_head.weight) * (det(final.weight) * rt)                            # (V, H)
            head_b = det(self.lm.lm_head.bias)
            lo = head.shape[0] - self.n_bins
            emb = det(self.lm.model.embed_tokens.weight)[lo:].contiguous()
            # the first layer's normed q/k/v of every action token (its input in a one-token pass
            # is the token's embedding alone): computed as a pass computes it, looked up there
            w3, b3, eps_in = layers[0][0], layers[0][1], layers[0][8]
            s = torch.baddbmm(eps_in, emb[:, None, :], emb[:, :, None]).view(-1, 1).rsqrt_()
            table0 = torch.mm(emb * s, w3) if b3 is None else torch.addmm(b3, emb * s, w3)
            self._packed = (layers, torch.full((1, 1, 1), float(final.variance_epsilon) * H), head.t().contiguous(),
                            head_b, head[lo:].t().contiguous(), None if head_b is None else head_b[lo:].clone(),
                            emb, table0, lo)
        self._key = key
        self._ws.clear()
        return self._packed

    def _workspace(self, B: int, L: int):
        """The static buffers of a (B, L) prefix and their per-pass views. The KV cache is
        ``(layers, 3, B, heads, T, head_dim)`` (T = L + 6; q is kept beside k and v so that one
        rotary write fills all three); the hidden state (updated in place), the norm, the q/k/v
        and the gate/up products are per-pass buffers of rows ``(position, batch)``. Kept across
        calls (a rollout decodes the same shapes every step; every position read is written
        first in each call)."""
        key = (B, L)
        ws = self._ws.get(key)
        if ws is not None:
            return ws
        if len(self._ws) >= 8:
            self._ws.clear()
        nl, nh, hd, H = len(self.lm.model.layers), self.heads, self.head_dim, self.hidden
        half = self.half
        I = self._packed[0][0][6].shape[0]
        T = L + N_ACTION - 1
        kv = torch.empty((nl, 3, B, nh, T, hd))

        def rows(N, h):
            """The per-row buffers of ``N`` rows of hidden state ``h``: (h, h as (N, 1, H) and
            (N, H, 1), Σ h² (N, 1, 1) and its (N, 1) view, the normed rows, gate/up, gate, up)."""
            s3, gu = torch.empty((N, 1, 1)), torch.empty((N, 2 * I))
            return (h, h.view(N, 1, H), h.view(N, H, 1), s3, s3.view(N, 1), torch.empty((N, H)), gu,
                    gu[:, :I], gu[:, I:])

        passes, p = [], 0
        for step in range(N_ACTION):
            q_len = L if step == 0 else 1
            n = p + q_len
            N = q_len * B
            h = torch.empty((N, H))
            full = rows(N, h)
            # the prefix pass's last layer: only the last position's rows go on past attention (its
            # output feeds nothing but the head); its k and v are still written for every position
            tail = rows(B, h[N - B:]) if q_len > 1 else None
            y = torch.empty((N, 3 * H))
            y6 = y.view(q_len, B, 3, nh, hd).permute(2, 1, 3, 0, 4)            # (3, B, nh, q_len, hd)
            views = []
            for li in range(nl):
                dst = kv[li, :, :, :, p:n]                                       # (3, B, nh, q_len, hd)
                last_layer = li == nl - 1 and tail is not None
                views.append((dst[..., :half], dst[..., half:], kv[li, 1, :, :, :n], kv[li, 2, :, :, :n],
                              kv[li, 0, :, :, n - 1:n] if last_layer else kv[li, 0, :, :, p:n],   # q
                              1 if last_layer else q_len, B if last_layer else N,
                              tail if last_layer else full, last_layer))
            passes.append((q_len, p, n, N, full, y, y6[..., :half], y6[..., half:], views,
                           self.cos3[p:n].permute(1, 2, 0, 3)[:, None], self.sin3[p:n].permute(1, 2, 0, 3)[:, None],
                           h[N - B:]))
            p = n
        ws = self._ws[key] = passes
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
        layers, eps_final, head, head_b, head_bins, head_bins_b, emb_bins, table0, lo = self.packed()
        B, L, H = x.shape
        if H != self.hidden:
            raise ValueError(f"minivla: prefix embeddings of width {H}, the decoder's is {self.hidden}")
        if x.device.type != "cpu":
            raise ValueError("minivla: the fused decode runs on the CPU")
        T = L + N_ACTION - 1
        if T > self.max_positions:
            raise ValueError(f"minivla: a prefix of {L} positions + {N_ACTION - 1} action tokens exceeds "
                             f"max_position_embeddings {self.max_positions}")
        passes = self._workspace(B, L)
        hooks = [_plain_pre_hooks(lay[-1]) for lay in layers]
        masks = cs = None
        if attention_mask is not None:
            am = attention_mask.to(device=x.device).long()
            if tuple(am.shape) != (B, L):
                raise ValueError(f"minivla: attention_mask of shape {tuple(am.shape)}, the prefix is ({B}, {L})")
            pad = am.eq(0)
            min_val = torch.finfo(torch.float32).min
            pos = (am.cumsum(-1) - 1).clamp(min=0)                            # (B, L): batching.positions
            pos = torch.cat([pos, pos[:, -1:] + torch.arange(1, N_ACTION, device=pos.device)], dim=1)   # (B, T)
            cs = (self.cos3[pos].permute(2, 0, 3, 1, 4), self.sin3[pos].permute(2, 0, 3, 1, 4))   # (3, B, nh, T, hd/2)
            m0 = torch.triu(torch.full((L, L), min_val), diagonal=1).expand(B, 1, L, L).clone()
            m0.masked_fill_(pad[:, None, None, :], min_val)                  # + the padding columns
            row = torch.zeros((B, 1, 1, T))                                  # later passes: the padding columns
            row[:, 0, 0, :L].masked_fill_(pad, min_val)
            masks = [m0] + [row[..., :ps[2]] for ps in passes[1:]]
        mm, addmm, baddbmm, mul, sdpa, silu = torch.mm, torch.addmm, torch.baddbmm, torch.mul, \
            F.scaled_dot_product_attention, torch._C._nn.silu
        passes[0][4][0].view(L, B, H).copy_(x.transpose(0, 1))              # rows (position, batch)
        first_w3, nxt = layers[0][0], None
        toks, logits = [], []
        for step, (q_len, p, n, N, full, y, y_lo, y_hi, views, cos, sin, last) in enumerate(passes):
            h, hr, hc, s3, s, hs = full[:6]
            if cs is not None:
                cos, sin = cs[0][..., p:n, :], cs[1][..., p:n, :]
            amask = None if masks is None else masks[step]
            for (w3, b3, wo, bo, wgu, bgu, wd, bd, eps_in, eps_post, down), \
                    (d_lo, d_hi, k, v, q, ql, Nr, rw, tail), pre in zip(layers, views, hooks):
                if w3 is first_w3 and step > 0:                               # the first layer's, per token
                    torch.index_select(table0, 0, nxt, out=y)
                else:
                    baddbmm(eps_in, hr, hc, out=s3)                           # Σ h² + H·eps per row
                    mul(h, s.rsqrt_(), out=hs)                                # the norm (its weight is in w3)
                    if b3 is None:
                        mm(hs, w3, out=y)
                    else:
                        addmm(b3, hs, w3, out=y)
                mul(y_lo, cos, out=d_lo)                                      # rotary q (scaled), k; v as is
                d_lo.addcmul_(y_hi, sin, value=-1.0)
                mul(y_hi, cos, out=d_hi)
                d_hi.addcmul_(y_lo, sin)
                hR, hrR, hcR, s3R, sR, hsR, gu, g, u = rw                     # the rows that go on
                if tail:
                    o = sdpa(q, k, v, attn_mask=None if amask is None else amask[..., -1:, :], scale=1.0)
                else:
                    o = sdpa(q, k, v, attn_mask=amask, is_causal=amask is None and ql > 1, scale=1.0)
                hR.addmm_(o.view(B, H) if ql == 1 else o.permute(2, 0, 1, 3).reshape(Nr, H), wo)   # o: (B, nh, ql, hd)
                if bo is not None:
                    hR.add_(bo)
                baddbmm(eps_post, hrR, hcR, out=s3R)
                mul(hR, sR.rsqrt_(), out=hsR)
                if bgu is None:
                    mm(hsR, wgu, out=gu)
                else:
                    addmm(bgu, hsR, wgu, out=gu)
                act = silu(g)
                act.mul_(u)                                                   # (Nr, I): down_proj's input
                if pre is None:                                               # hooks we cannot call by hand
                    hR.add_(down(act.view(ql, B, -1).transpose(0, 1)).transpose(0, 1).reshape(Nr, H))
                    continue
                if pre:                                                       # as Module.__call__: (B, ql, I)
                    a3 = arg = act.view(B, 1, -1) if ql == 1 else act.view(ql, B, -1).transpose(0, 1)
                    for hook, with_kw in pre:
                        res = hook(down, (a3,), {}) if with_kw else hook(down, (a3,))
                        if res is not None:
                            if with_kw:
                                res = res[0]
                            a3 = res[0] if isinstance(res, tuple) else res
                    if a3 is not arg:                                         # a hook replaced the input
                        act = a3.transpose(0, 1).reshape(Nr, -1)
                hR.addmm_(act, wd)
                if bd is not None:
                    hR.add_(bd)
            if return_logits or head_bins_b is not None:
                r = baddbmm(eps_final, last.view(B, 1, H), last.view(B, H, 1)).view(B, 1).rsqrt_()
                last = last * r
            if return_logits:
                lg = mm(last, head) if head_b is None else addmm(head_b, last, head)
                logits.append(lg)
                nxt = lg[:, lo:].argmax(-1)
            else:
                z = mm(last, head_bins) if head_bins_b is None else addmm(head_bins_b, last, head_bins)
                nxt = z.argmax(-1)                                            # (B,) index among the action ids
            toks.append(nxt)
            if step + 1 < N_ACTION:
                torch.index_select(emb_bins, 0, nxt, out=passes[step + 1][4][0])   # the next pass's rows
        ids = torch.stack(toks, 1).add_(lo)
        if return_logits:
            return ids, torch.stack(logits, 1)
        return ids
