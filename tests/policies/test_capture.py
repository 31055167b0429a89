"""Every-layer capture at ``mlp.down_proj`` on the CPU mini-VLA: all layers, the last decoding
pass averaged over its positions, fp16, hooks removed on exit and on error."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers_rollout import tiny_policy

from earlywarn.policies.capture import ActivationCapture, capture_layers_once, resolve_layers

INSTR = "put both the alphabet soup and the tomato sauce in the basket"


@pytest.fixture(scope="module")
def pol():
    return tiny_policy(0)


@pytest.fixture(scope="module")
def img(pol):
    return np.random.default_rng(1).integers(0, 256, size=(pol.image_size,) * 2 + (3,), dtype=np.uint8)


def _reference(pol, img):
    """Inputs of every layer's down_proj during the last of the 7 decoding passes, recorded with
    an independent forward hook on the MLP's act_fn product (what down_proj receives), in the
    transformers decode (``LlamaMLP.forward`` runs there; the policy's own fused decode calls
    the MLP's submodules itself)."""
    from earlywarn.policies.minivla.policy import MiniVLA

    pol = MiniVLA(pol.model, pol.tokenizer, pol.norm, proprio_norm=pol.proprio_norm, decode="transformers")
    seen = {}
    handles = []
    for i, layer in enumerate(pol.decoder_layers()):
        mlp = layer.mlp

        def hook(mod, args, out, i=i, mlp=mlp):
            x = args[0]
            seen.setdefault(i, []).append((mlp.act_fn(mlp.gate_proj(x)) * mlp.up_proj(x)).detach().clone())
        handles.append(mlp.register_forward_hook(hook))
    try:
        action = pol.act(img, INSTR)
    finally:
        for h in handles:
            h.remove()
    return action, seen


def test_all_layers_last_pass_mean_fp16(pol, img):
    ref_action, seen = _reference(pol, img)
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        cap.reset()
        action = pol.act(img, INSTR)
        acts = cap.collect()
        assert cap.passes == 7                                 # prefix + one pass per later token
    assert np.array_equal(action, ref_action)                  # hooks do not change the action
    n = len(pol.decoder_layers())
    assert cap.layers == list(range(n)) and acts.shape == (n, pol.mlp_dim)
    assert acts.dtype == np.float16
    for i in range(n):
        passes = seen[i]
        assert len(passes) == 7
        assert passes[0].shape[1] > 1 and passes[-1].shape[1] == 1    # prefix pass vs last pass
        want = passes[-1][0].float().mean(0).to(torch.float16).numpy()
        np.testing.assert_allclose(acts[i].astype(np.float32), want.astype(np.float32), rtol=2e-3,
                                   atol=2e-3)
        # it is not the prefix pass's mean
        assert not np.allclose(acts[i], passes[0][0].float().mean(0).numpy(), atol=1e-3)
    assert len({acts[i].tobytes() for i in range(n)}) == n     # one row per layer, distinct


def test_subset_of_layers_and_collect_into_buffer(pol, img):
    with ActivationCapture(pol.decoder_layers(), [2, 0]) as cap:
        cap.reset()
        pol.act(img, INSTR)
        buf = np.zeros((2, pol.mlp_dim), np.float16)
        out = cap.collect(out=buf)
        assert out is buf and cap.layers == [0, 2]
    with ActivationCapture(pol.decoder_layers(), "all") as cap_all:
        cap_all.reset()
        pol.act(img, INSTR)
        full = cap_all.collect()
    assert np.array_equal(buf, full[[0, 2]])
    with pytest.raises(ValueError, match=r"capture.layers has layer 9"):
        resolve_layers([0, 9], 3)


def _n_hooks(pol):
    return sum(len(layer.mlp.down_proj._forward_pre_hooks) for layer in pol.decoder_layers())


def test_hooks_removed_on_exit_and_on_error(pol, img):
    assert _n_hooks(pol) == 0
    with ActivationCapture(pol.decoder_layers(), "all"):
        assert _n_hooks(pol) == len(pol.decoder_layers())
    assert _n_hooks(pol) == 0
    with pytest.raises(ZeroDivisionError):
        with ActivationCapture(pol.decoder_layers(), "all") as cap:
            cap.reset()
            pol.act(img, INSTR)
            1 / 0
    assert _n_hooks(pol) == 0
    _, acts = capture_layers_once(pol.decoder_layers(), [1], lambda: pol.act(img, INSTR))
    assert acts.shape == (1, pol.mlp_dim) and _n_hooks(pol) == 0


def test_collect_without_a_pass_fails_loudly(pol):
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        cap.reset()
        with pytest.raises(RuntimeError, match="no forward pass reached layers"):
            cap.collect()
