"""The mini-VLA's fused decode (``policies/minivla/fused.py``, the default ``decode="fused"``)
against the transformers path it replaces (``decode="transformers"``: ``LlamaForCausalLM.forward``
per pass, the reference), on the committed checkpoint and on freshly built untrained models
(with and without biases): the same action tokens, the same logits (float32 rounding), the same
activations captured by the forward pre-hooks on every layer's ``mlp.down_proj`` (7 passes, the
final one kept) up to one float16 step, for one image, for a batch (the disagreement decode), for
left-padded rows of different instructions (``act_envs``), after the weights change in place (no
stale folded copies), with hooks that replace the input or need the module; and the image
encoder's inference path (channels-last weight copies) against its modules."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers_rollout import REPO

from earlywarn.policies.batching import left_pad
from earlywarn.policies.capture import ActivationCapture
from earlywarn.policies.minivla.fused import FusedDecoder
from earlywarn.policies.minivla.policy import N_BINS, MiniVLA, MiniVLAConfig
from earlywarn.policies.minivla.tokenizer import ProjectTokenizer

INSTRS = ["put both the alphabet soup and the tomato sauce in the basket", "pick up the book",
          "turn on the stove and put the moka pot on it"]
SMALL = MiniVLAConfig(image_size=64, enc_channels=(16, 16, 32, 32), hidden=64, intermediate=128,
                      layers=3, heads=4, proprio=True)
CKPT = REPO / "resources" / "minivla" / "policy.pt"


def _pair(make):
    """The same weights behind both decodes."""
    fused = make()
    ref = MiniVLA(fused.model, fused.tokenizer, fused.norm, proprio_norm=fused.proprio_norm, decode="transformers")
    return fused, ref


def _with_biases(pol, seed):
    """``pol`` with biases on q, k, v, o and on the LM head (a LlamaForCausalLM with
    ``attention_bias`` and a biased head; random values), so the decode's bias paths run."""
    from transformers import LlamaForCausalLM

    lm = pol.model.language_model
    cfg = lm.config.to_dict()
    cfg["attention_bias"] = True
    g = torch.random.fork_rng()
    with g:
        torch.manual_seed(seed)
        new = LlamaForCausalLM(type(lm.config)(**cfg))
        new.lm_head = torch.nn.Linear(lm.config.hidden_size, lm.config.vocab_size, bias=True)
        with torch.no_grad():
            for mod in new.modules():
                if isinstance(mod, torch.nn.Linear) and mod.bias is not None:
                    mod.bias.normal_(0, 0.2)
    pol.model.language_model = new.eval()
    return pol


@pytest.fixture(scope="module", params=["committed", "untrained-default", "untrained-small", "small-biased"])
def pair(request):
    torch.set_num_threads(1)
    if request.param == "committed":
        if not CKPT.exists():
            pytest.skip("no committed checkpoint")
        return _pair(lambda: MiniVLA.load(CKPT))
    if request.param == "untrained-default":
        return _pair(lambda: MiniVLA.build_untrained(seed=11, cfg=MiniVLAConfig(proprio=True),
                                                     tokenizer=ProjectTokenizer(INSTRS)))
    if request.param == "small-biased":
        return _pair(lambda: _with_biases(MiniVLA.build_untrained(seed=6, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS)), 6))
    return _pair(lambda: MiniVLA.build_untrained(seed=5, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS)))


def _inputs(pol, n, seed):
    """Smooth random images with a bright square (so the policy's logits vary), random states."""
    rng = np.random.default_rng(seed)
    S = pol.image_size
    out = []
    for _ in range(n):
        img = rng.integers(0, 256, (S // 8, S // 8, 3)).repeat(8, 0).repeat(8, 1).astype(np.uint8)
        y, x = rng.integers(0, S - S // 6, 2)
        img[y:y + S // 6, x:x + S // 6] = 255
        out.append((img, rng.normal(size=11).astype(np.float32)))
    return out


def fp16_steps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise distance between two float16 arrays in float16 steps (units in the last place:
    adjacent float16 values are 1 apart, across zero too)."""
    def ordinal(x):
        i = np.asarray(x, dtype=np.float16).view(np.int16).astype(np.int64)
        return np.where(i < 0, -(i & 0x7FFF), i)
    return np.abs(ordinal(a) - ordinal(b))


def test_fp16_steps_counts_float16_steps():
    one = np.float16(1.0)
    up = np.nextafter(one, np.float16(2))
    assert fp16_steps(np.array([one]), np.array([one])).max() == 0
    assert fp16_steps(np.array([one]), np.array([up])).max() == 1
    assert fp16_steps(np.array([one, 2.0]), np.array([one, 2.5])).tolist() == [0, 256]   # 2.0 -> 2.5: 256 x 2^-9
    tiny = np.nextafter(np.float16(0), np.float16(1))
    assert fp16_steps(np.array([tiny]), np.array([-tiny])).max() == 2          # +min -> 0 -> -min


def _close(a, b):
    """fp16 captures (..., d) of the two paths, equal within float16 storage: each value at most
    one float16 step from the reference's, or, where float32 rounding of the same sums is itself
    more than a float16 step of a small value, within 1e-5 of its row's largest magnitude."""
    a, b = np.asarray(a, dtype=np.float16), np.asarray(b, dtype=np.float16)
    scale = np.abs(b.astype(np.float32)).max(axis=-1, keepdims=True)
    diff = np.abs(a.astype(np.float32) - b.astype(np.float32))
    return a.shape == b.shape and bool(np.all((fp16_steps(a, b) <= 1) | (diff <= 1e-5 * scale)))


def test_close_is_float16_storage_equality():
    b = np.array([[10.0, 0.1656, -0.0001475]], dtype=np.float16)
    assert _close(b, b)
    assert _close(np.array([[10.0, 0.1658, -0.0001471]], dtype=np.float16), b)    # 1 step; 3 steps but 4e-8 of 10
    assert not _close(np.array([[10.0, 0.1660, -0.0001475]], dtype=np.float16), b)  # 2 steps at 0.17
    assert not _close(np.array([[10.0, 0.1656, -0.0003]], dtype=np.float16), b)     # 1.5e-4 > 1e-5 x 10


def test_same_tokens_logits_and_captures(pair):
    fused, ref = pair
    m = fused.model
    dec = FusedDecoder(m.language_model, N_BINS)
    with ActivationCapture(fused.decoder_layers(), "all") as cap:
        for i, (img, st) in enumerate(_inputs(fused, 6, seed=1)):
            instr = INSTRS[i % 3]
            cap.reset()
            a = fused.act_tokens(img, instr, st)
            ca, pa = cap.collect(), cap.passes
            cap.reset()
            b = ref.act_tokens(img, instr, st)
            cb, pb = cap.collect(), cap.passes
            assert np.array_equal(a, b) and pa == pb == 7
            assert _close(ca, cb)
            with torch.no_grad():
                x = m.prefix_embeddings(torch.from_numpy(img)[None], fused.prompt_tensor(instr),
                                        fused._proprio_tensor(st, 1))
                ids_l, lg_l = dec.decode(x, return_logits=True)
                ids_r, lg_r = m.decode_prefix(x, return_logits=True)
            assert torch.equal(ids_l, ids_r) and lg_l.shape == lg_r.shape == (1, 7, m.cfg.vocab_size)
            assert torch.allclose(lg_l, lg_r, atol=1e-4, rtol=1e-4)
            assert np.array_equal(ids_l[0].numpy(), a)


def test_batch_and_disagreement_decode(pair):
    """act_with_samples: one batched decode of 1 + 3 images; act_batch of 4 images."""
    fused, ref = pair
    (img, st), *rest = _inputs(fused, 4, seed=2)
    noisy = np.stack([r[0] for r in rest])
    with ActivationCapture(fused.decoder_layers(), "all") as cap:
        cap.reset()
        a, ea = fused.act_with_samples(img, noisy, INSTRS[0], st)
        ca = cap.collect()
        cap.reset()
        b, eb = ref.act_with_samples(img, noisy, INSTRS[0], st)
        cb = cap.collect()
    assert np.array_equal(a, b) and np.array_equal(ea, eb) and _close(ca, cb)
    assert np.array_equal(fused.act_batch(noisy, INSTRS[1], st), ref.act_batch(noisy, INSTRS[1], st))


def test_left_padded_rows(pair):
    """act_envs: rows of three instructions (prompts of different length, left-padded)."""
    fused, ref = pair
    rows = _inputs(fused, 5, seed=3)
    images = np.stack([r[0] for r in rows])
    states = [r[1] for r in rows]
    instrs = [INSTRS[i % 3] for i in range(5)]
    with ActivationCapture(fused.decoder_layers(), "all") as cap:
        a, ca = fused.act_envs(images, instrs, states, capture=cap)
        b, cb = ref.act_envs(images, instrs, states, capture=cap)
    assert np.array_equal(a, b) and ca.shape == cb.shape == (5, fused.n_layers, fused.mlp_dim)
    assert _close(ca, cb)
    m = fused.model
    with torch.no_grad():
        x, mask = left_pad(m.prefix_rows(torch.from_numpy(images), [fused.prompt_tensor(s) for s in instrs],
                                         fused._proprio_tensor(np.stack(states), 5)))
        assert mask is not None and not bool(mask.all())            # padding is exercised
        ids_l, lg_l = FusedDecoder(m.language_model, N_BINS).decode(x, mask, return_logits=True)
        ids_r, lg_r = m.decode_prefix(x, mask, return_logits=True)
    assert torch.equal(ids_l, ids_r) and torch.allclose(lg_l, lg_r, atol=1e-4, rtol=1e-4)


def test_hook_inputs_per_pass():
    """The pre-hooks see what Module.__call__ would pass (B, q_len, I) on every pass: the prefix
    pass (B, L, I) on every layer but the last, which carries only the last position (B, 1, I);
    the six one-token passes (B, 1, I); and the values the transformers path gives there."""
    torch.set_num_threads(1)
    fused, ref = _pair(lambda: MiniVLA.build_untrained(seed=9, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS)))
    inputs = _inputs(fused, 3, seed=6)
    images, st = np.stack([i[0] for i in inputs]), inputs[0][1]
    seen = {"fused": [], "ref": []}
    which = ["fused"]
    layers = fused.decoder_layers()
    handles = [layer.mlp.down_proj.register_forward_pre_hook(
        lambda mod, args, li=li: seen[which[0]].append((li, args[0].detach().clone()))) for li, layer in enumerate(layers)]
    try:
        fused.act_batch(images, INSTRS[0], st)
        which[0] = "ref"
        ref.act_batch(images, INSTRS[0], st)
    finally:
        for h in handles:
            h.remove()
    nl, B, I = len(layers), len(images), fused.mlp_dim
    assert [li for li, _ in seen["fused"]] == [li for li, _ in seen["ref"]] == list(range(nl)) * 7
    L = seen["ref"][0][1].shape[1]
    for k, ((li, f), (_, r)) in enumerate(zip(seen["fused"], seen["ref"])):
        if k < nl and li < nl - 1:                                  # the prefix pass
            assert f.shape == r.shape == (B, L, I)
        elif k < nl:                                                # its last layer: the last position
            assert f.shape == (B, 1, I) and r.shape == (B, L, I)
            r = r[:, -1:]
        else:
            assert f.shape == r.shape == (B, 1, I)
        assert _close(f.half().numpy(), r.half().numpy()), (k, li)


def test_hooks_that_replace_the_input_or_need_the_module():
    """A pre-hook that returns a new input, and a forward (post) hook, act on the fused decode as
    on the transformers path (Module.__call__): the same tokens, and the tokens change."""
    torch.set_num_threads(1)
    fused, ref = _pair(lambda: MiniVLA.build_untrained(seed=12, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS)))
    inputs = _inputs(fused, 6, seed=7)
    plain = [fused.act_tokens(img, INSTRS[1], st) for img, st in inputs]
    down = fused.decoder_layers()[1].mlp.down_proj
    for register in (lambda: down.register_forward_pre_hook(lambda mod, args: (args[0] * 3.0,)),
                     lambda: down.register_forward_pre_hook(lambda mod, args, kw: ((args[0] * 3.0,), kw), with_kwargs=True),
                     lambda: down.register_forward_hook(lambda mod, args, out: out * -2.0)):
        h = register()
        try:
            got = [fused.act_tokens(img, INSTRS[1], st) for img, st in inputs]
            want = [ref.act_tokens(img, INSTRS[1], st) for img, st in inputs]
        finally:
            h.remove()
        assert [g.tolist() for g in got] == [w.tolist() for w in want]
        assert any(not np.array_equal(g, p) for g, p in zip(got, plain))


def test_follows_weights_changed_in_place():
    """The folded copies (stacked, norm weights multiplied in, the first layer's per-token table)
    are rebuilt when a weight changes (training, loading another state dict), so the fused decode
    never uses stale weights."""
    torch.set_num_threads(1)
    fused, ref = _pair(lambda: MiniVLA.build_untrained(seed=7, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS)))
    inputs = _inputs(fused, 8, seed=4)
    before = [fused.act_tokens(img, INSTRS[0], st) for img, st in inputs]
    other = MiniVLA.build_untrained(seed=8, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS))
    with torch.no_grad():
        for layer, src in zip(fused.decoder_layers(), other.decoder_layers()):
            layer.self_attn.k_proj.weight.copy_(src.self_attn.k_proj.weight)
            layer.mlp.up_proj.weight.mul_(3.0)
            layer.input_layernorm.weight.mul_(1.5)
        fused.model.language_model.model.embed_tokens.weight.mul_(2.0)
    after = [fused.act_tokens(img, INSTRS[0], st) for img, st in inputs]
    assert [ref.act_tokens(img, INSTRS[0], st).tolist() for img, st in inputs] == [a.tolist() for a in after]
    assert any(not np.array_equal(a, b) for a, b in zip(before, after))


def test_encoder_inference_path_equals_modules(pair):
    """With autograd off the image encoder runs channels-last copies of its convolution weights:
    the same patch embeddings as its modules (autograd on), and the copies follow weight changes."""
    fused, _ = pair
    m = fused.model
    imgs = torch.from_numpy(np.stack([i[0] for i in _inputs(fused, 3, seed=8)]))
    with torch.no_grad():
        fast = m.patch_embeddings(imgs)
    slow = m.patch_embeddings(imgs).detach()                          # autograd on: the modules
    assert torch.allclose(fast, slow, rtol=1e-5, atol=1e-6)
    conv = m.vision_backbone.net[0]
    with torch.no_grad():
        conv.weight.mul_(-1.0)
    try:
        with torch.no_grad():
            changed = m.patch_embeddings(imgs)
        changed_slow = m.patch_embeddings(imgs).detach()
    finally:
        with torch.no_grad():
            conv.weight.mul_(-1.0)
    assert not torch.allclose(changed, fast, atol=1e-3)
    assert torch.allclose(changed, changed_slow, rtol=1e-5, atol=1e-6)


def test_decode_choice_errors():
    pol = MiniVLA.build_untrained(seed=1, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS))
    pol.decode = "fast"
    img, st = _inputs(pol, 1, seed=5)[0]
    with pytest.raises(ValueError, match=r"^minivla: decode = 'fast' is not allowed \(allowed values: fused, transformers\)$"):
        pol.act(img, INSTRS[0], st)
    assert pol.describe()["decode"] == "fast"
