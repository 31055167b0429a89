"""The mini-VLA's lean decode (``policies/minivla/lean.py``, the default ``decode="lean"``)
against the transformers path it replaces (``decode="transformers"``: ``LlamaForCausalLM.forward``
per pass), on the committed checkpoint and on freshly built untrained models: the same action
tokens, the same logits (float32 rounding), the same activations captured by the forward
pre-hooks on every layer's ``mlp.down_proj`` (7 passes, the final one kept), for one image, for a
batch (the disagreement decode), for left-padded rows of different instructions (``act_envs``),
and after the weights change in place (no stale stacked copies)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers_rollout import REPO

from earlywarn.policies.batching import left_pad
from earlywarn.policies.capture import ActivationCapture
from earlywarn.policies.minivla.lean import LeanDecoder
from earlywarn.policies.minivla.policy import N_BINS, MiniVLA, MiniVLAConfig
from earlywarn.policies.minivla.tokenizer import ProjectTokenizer

INSTRS = ["put both the alphabet soup and the tomato sauce in the basket", "pick up the book",
          "turn on the stove and put the moka pot on it"]
SMALL = MiniVLAConfig(image_size=64, enc_channels=(16, 16, 32, 32), hidden=64, intermediate=128,
                      layers=3, heads=4, proprio=True)
CKPT = REPO / "resources" / "minivla" / "policy.pt"


def _pair(make):
    """The same weights behind both decodes."""
    lean = make()
    ref = MiniVLA(lean.model, lean.tokenizer, lean.norm, proprio_norm=lean.proprio_norm, decode="transformers")
    return lean, ref


@pytest.fixture(scope="module", params=["committed", "untrained-default", "untrained-small"])
def pair(request):
    torch.set_num_threads(1)
    if request.param == "committed":
        if not CKPT.exists():
            pytest.skip("no committed checkpoint")
        return _pair(lambda: MiniVLA.load(CKPT))
    if request.param == "untrained-default":
        return _pair(lambda: MiniVLA.build_untrained(seed=11, cfg=MiniVLAConfig(proprio=True),
                                                     tokenizer=ProjectTokenizer(INSTRS)))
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


def _close(a, b):
    """fp16 captures of the two paths: equal up to float32 rounding of the same arithmetic."""
    a, b = a.astype(np.float32), b.astype(np.float32)
    return np.abs(a - b).max() <= 1e-3 * max(1.0, np.abs(b).max())


def test_same_tokens_logits_and_captures(pair):
    lean, ref = pair
    m = lean.model
    dec = LeanDecoder(m.language_model, N_BINS)
    with ActivationCapture(lean.decoder_layers(), "all") as cap:
        for i, (img, st) in enumerate(_inputs(lean, 6, seed=1)):
            instr = INSTRS[i % 3]
            cap.reset()
            a = lean.act_tokens(img, instr, st)
            ca, pa = cap.collect(), cap.passes
            cap.reset()
            b = ref.act_tokens(img, instr, st)
            cb, pb = cap.collect(), cap.passes
            assert np.array_equal(a, b) and pa == pb == 7
            assert _close(ca, cb)
            with torch.no_grad():
                x = m.prefix_embeddings(torch.from_numpy(img)[None], lean.prompt_tensor(instr),
                                        lean._proprio_tensor(st, 1))
                ids_l, lg_l = dec.decode(x, return_logits=True)
                ids_r, lg_r = m.decode_prefix(x, return_logits=True)
            assert torch.equal(ids_l, ids_r) and lg_l.shape == lg_r.shape == (1, 7, m.cfg.vocab_size)
            assert torch.allclose(lg_l, lg_r, atol=1e-4, rtol=1e-4)
            assert np.array_equal(ids_l[0].numpy(), a)


def test_batch_and_disagreement_decode(pair):
    """act_with_samples: one batched decode of 1 + 3 images; act_batch of 4 images."""
    lean, ref = pair
    (img, st), *rest = _inputs(lean, 4, seed=2)
    noisy = np.stack([r[0] for r in rest])
    with ActivationCapture(lean.decoder_layers(), "all") as cap:
        cap.reset()
        a, ea = lean.act_with_samples(img, noisy, INSTRS[0], st)
        ca = cap.collect()
        cap.reset()
        b, eb = ref.act_with_samples(img, noisy, INSTRS[0], st)
        cb = cap.collect()
    assert np.array_equal(a, b) and np.array_equal(ea, eb) and _close(ca, cb)
    assert np.array_equal(lean.act_batch(noisy, INSTRS[1], st), ref.act_batch(noisy, INSTRS[1], st))


def test_left_padded_rows(pair):
    """act_envs: rows of three instructions (prompts of different length, left-padded)."""
    lean, ref = pair
    rows = _inputs(lean, 5, seed=3)
    images = np.stack([r[0] for r in rows])
    states = [r[1] for r in rows]
    instrs = [INSTRS[i % 3] for i in range(5)]
    with ActivationCapture(lean.decoder_layers(), "all") as cap:
        a, ca = lean.act_envs(images, instrs, states, capture=cap)
        b, cb = ref.act_envs(images, instrs, states, capture=cap)
    assert np.array_equal(a, b) and ca.shape == cb.shape == (5, lean.n_layers, lean.mlp_dim)
    assert _close(ca, cb)
    m = lean.model
    with torch.no_grad():
        x, mask = left_pad(m.prefix_rows(torch.from_numpy(images), [lean.prompt_tensor(s) for s in instrs],
                                         lean._proprio_tensor(np.stack(states), 5)))
        assert mask is not None and not bool(mask.all())            # padding is exercised
        ids_l, lg_l = LeanDecoder(m.language_model, N_BINS).decode(x, mask, return_logits=True)
        ids_r, lg_r = m.decode_prefix(x, mask, return_logits=True)
    assert torch.equal(ids_l, ids_r) and torch.allclose(lg_l, lg_r, atol=1e-4, rtol=1e-4)


def test_follows_weights_changed_in_place():
    """The stacked q/k/v and gate/up copies are rebuilt when a weight changes (training, loading
    another state dict), so the lean decode never uses stale weights."""
    torch.set_num_threads(1)
    lean, ref = _pair(lambda: MiniVLA.build_untrained(seed=7, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS)))
    inputs = _inputs(lean, 8, seed=4)
    before = [lean.act_tokens(img, INSTRS[0], st) for img, st in inputs]
    other = MiniVLA.build_untrained(seed=8, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS))
    with torch.no_grad():
        for layer, src in zip(lean.decoder_layers(), other.decoder_layers()):
            layer.self_attn.k_proj.weight.copy_(src.self_attn.k_proj.weight)
            layer.mlp.up_proj.weight.mul_(3.0)
    after = [lean.act_tokens(img, INSTRS[0], st) for img, st in inputs]
    assert [ref.act_tokens(img, INSTRS[0], st).tolist() for img, st in inputs] == [a.tolist() for a in after]
    assert any(not np.array_equal(a, b) for a, b in zip(before, after))


def test_decode_choice_errors():
    pol = MiniVLA.build_untrained(seed=1, cfg=SMALL, tokenizer=ProjectTokenizer(INSTRS))
    pol.decode = "fast"
    img, st = _inputs(pol, 1, seed=5)[0]
    with pytest.raises(ValueError, match=r"^minivla: decode = 'fast' is not allowed \(allowed values: lean, transformers\)$"):
        pol.act(img, INSTRS[0], st)
    assert pol.describe()["decode"] == "fast"
