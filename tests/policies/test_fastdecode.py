"""fastdecode: the static-cache path gives eager greedy tokens and capture still works.

CPU tests run FastActionDecoder without CUDA graphs (the same static-cache code the graphs
capture); the CUDA-graph tests run only where CUDA is available.
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from transformers import LlamaConfig, LlamaForCausalLM

from earlywarn.policies.capture import ActivationCapture
from earlywarn.policies.openvla.fastdecode import FastActionDecoder, _call_pre_hooks, _shared_rotary, prismatic_prefix_embeds

HID = 64


def _lm(seed=0, attn="sdpa", layers=3, heads=4, kv_heads=None):
    torch.manual_seed(seed)
    cfg = LlamaConfig(vocab_size=300, hidden_size=HID, intermediate_size=96, num_hidden_layers=layers,
                      num_attention_heads=heads, num_key_value_heads=kv_heads or heads,
                      max_position_embeddings=128, eos_token_id=None, pad_token_id=0,
                      attn_implementation=attn)
    lm = LlamaForCausalLM(cfg).eval()
    lm.generation_config.eos_token_id = None
    return lm


@pytest.fixture(scope="module")
def lm():
    torch.set_num_threads(1)
    return _lm()


def _eager(lm, emb, n=7):
    with torch.no_grad():
        mask = torch.ones(emb.shape[:2], dtype=torch.long, device=emb.device)
        return lm.generate(inputs_embeds=emb, attention_mask=mask, max_new_tokens=n, do_sample=False,
                           pad_token_id=0)


def _emb(seed, L):
    g = torch.Generator().manual_seed(seed)
    return torch.randn((1, L, HID), generator=g)


@pytest.mark.parametrize("opts", [{}, {"exact_layout": False}, {"share_rotary": False}])
def test_static_cache_tokens_equal_eager_generate(lm, opts):
    dec = FastActionDecoder(lm, n_action_tokens=7, max_prefix_len=40, **opts)
    assert not dec.use_cuda_graphs
    for i, L in enumerate([5, 23, 40, 23, 1]):   # repeats and the extremes reuse the buffers
        emb = _emb(i, L)
        got = dec.generate(emb)
        assert got.shape == (1, 7) and got.dtype == torch.int64
        assert torch.equal(got, _eager(lm, emb))


def test_grouped_query_attention_and_other_action_lengths():
    lm = _lm(seed=1, heads=4, kv_heads=2)
    for n in (1, 3):
        dec = FastActionDecoder(lm, n_action_tokens=n, max_prefix_len=30)
        emb = _emb(7, 12)
        assert torch.equal(dec.generate(emb), _eager(lm, emb, n))


def test_capture_sees_every_pass_and_same_activations(lm):
    dec = FastActionDecoder(lm, 7, max_prefix_len=32)
    emb = _emb(3, 17)
    with ActivationCapture(lm.model.layers, "all") as cap:
        cap.reset()
        _eager(lm, emb)
        ref, ref_passes = cap.collect(), cap.passes
        cap.reset()
        dec.generate(emb)
        got, got_passes = cap.collect(), cap.passes
    assert ref_passes == got_passes == 7
    assert got.shape == (3, 96) and got.dtype == np.float16
    np.testing.assert_array_equal(got, ref)


def test_batched_rows_equal_single_rows_and_capture_splits(lm):
    """batch_size 4: 4 rows, then 2 rows (filler rows), of one length each call; every row's
    tokens equal its own eager generate, captured rows equal its own capture."""
    dec = FastActionDecoder(lm, 7, max_prefix_len=32, batch_size=4)
    assert dec.cache.key_cache[0].shape[0] == 4
    with ActivationCapture(lm.model.layers, "all") as cap:
        for n_rows, L, seed in ((4, 13, 0), (2, 13, 10), (3, 21, 20)):
            emb = torch.cat([_emb(seed + i, L) for i in range(n_rows)])
            cap.reset()
            got = dec.generate(emb)
            assert got.shape == (n_rows, 7) and cap.passes == 7
            rows = cap.collect_rows(range(n_rows))
            assert rows.shape == (n_rows, 3, 96)
            for i in range(n_rows):
                cap.reset()
                ref = _eager(lm, emb[i:i + 1])
                assert torch.equal(got[i:i + 1], ref), (n_rows, L, i)
                np.testing.assert_allclose(rows[i].astype(np.float32), cap.collect().astype(np.float32),
                                           rtol=2e-3, atol=2e-3)
    with pytest.raises(ValueError, match="batch_size=4"):
        dec.generate(torch.zeros(5, 4, HID))


def test_shared_rotary_is_restored_and_changes_nothing(lm):
    own = [layer.self_attn.rotary_emb for layer in lm.model.layers]
    dec = FastActionDecoder(lm, 7, max_prefix_len=32)
    assert dec.share_rotary
    emb = _emb(4, 9)
    dec.generate(emb)
    assert [layer.self_attn.rotary_emb for layer in lm.model.layers] == own
    # the rotary is computed once per pass, by the first layer's module
    calls = []
    h = own[0].register_forward_hook(lambda m, a, o: calls.append(1))
    try:
        dec.generate(emb)
    finally:
        h.remove()
    assert len(calls) == 7


def test_shared_rotary_refused_when_layers_differ():
    lm = _lm(seed=2)
    assert _shared_rotary(lm.model.layers) is not None
    lm.model.layers[1].self_attn.rotary_emb.inv_freq.mul_(2.0)
    assert _shared_rotary(lm.model.layers) is None
    dec = FastActionDecoder(lm, 7, max_prefix_len=20)
    assert not dec.share_rotary
    emb = _emb(5, 8)
    assert torch.equal(dec.generate(emb), _eager(lm, emb))


def test_bad_inputs(lm):
    dec = FastActionDecoder(lm, 7, max_prefix_len=16)
    with pytest.raises(ValueError, match="prefix length 17"):
        dec.generate(_emb(0, 17))
    with pytest.raises(ValueError, match=r"\(b, L, hidden\) with 1 <= b <= batch_size=1"):
        dec.generate(torch.zeros(2, 4, HID))
    with pytest.raises(ValueError, match="all ones"):
        dec.generate(_emb(0, 4), attention_mask=torch.tensor([[1, 1, 0, 1]]))
    dec.generate(_emb(0, 4), attention_mask=torch.ones(1, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="CUDA device"):
        FastActionDecoder(lm, 7, use_cuda_graphs=True)
    with pytest.raises(ValueError, match=">= 1"):
        FastActionDecoder(lm, 0)
    with pytest.raises(ValueError, match="sdpa"):
        FastActionDecoder(_lm(attn="eager"), 7)
    with pytest.raises(ValueError, match="outside"):
        dec.cache.begin(0, 10_000)


def test_replayed_pre_hook_may_not_modify_input(lm):
    mod = lm.model.layers[0].mlp.down_proj
    seen = []
    h1 = mod.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    x = torch.zeros(1, 1, 96)
    try:
        _call_pre_hooks(mod, x)
        assert seen and seen[0] is x
        h2 = mod.register_forward_pre_hook(lambda m, a: (a[0] * 2,))
        with pytest.raises(RuntimeError, match="returned a value"):
            _call_pre_hooks(mod, x)
        h2.remove()
    finally:
        h1.remove()


def test_prismatic_prefix_embeds_puts_patches_after_bos():
    class FakeVLA(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.emb = torch.nn.Embedding(10, 4)
            self.vision_backbone = torch.nn.Flatten(2)           # (1, C, H, W) -> (1, C, H*W)
            self.projector = torch.nn.Linear(6, 4)

        def get_input_embeddings(self):
            return self.emb

    vla = FakeVLA()
    ids = torch.tensor([[1, 5, 6]])
    pix = torch.randn(1, 3, 2, 3)                                # 3 "patches" of 6 features
    out = prismatic_prefix_embeds(vla, ids, pix)
    assert out.shape == (1, 6, 4)
    torch.testing.assert_close(out[:, 0], vla.emb(ids)[:, 0])
    torch.testing.assert_close(out[:, 1:4], vla.projector(pix.flatten(2)))
    torch.testing.assert_close(out[:, 4:], vla.emb(ids)[:, 1:])


def test_benchmark_script_runs_tiny(tmp_path):
    """benchmarks/capture_gpu.py end to end on a tiny model (no timing is checked)."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "capture_gpu.py"
    spec = importlib.util.spec_from_file_location("capture_gpu", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "r.md"
    s = mod.main(["--tiny", "--steps", "2", "--warmup", "0", "--prompts", "2", "--capture", "0,all", "--episode-steps", "4",
                  "--device", "cpu", "--out", str(out)])
    assert s["same_tokens"] == {"eager-repeat": 2, "fast": 2}   # CPU: deterministic
    text = out.read_text()
    assert "## Ratios" in text and "| eager |" in text


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@cuda
def test_cuda_graphs_equal_eager_and_capture():
    lm = _lm(seed=4).to("cuda", torch.bfloat16)
    lm.generation_config.eos_token_id = None
    dec = FastActionDecoder(lm, 7, max_prefix_len=40)
    assert dec.use_cuda_graphs
    with ActivationCapture(lm.model.layers, "all") as cap:
        for i, L in enumerate([20, 31, 20]):
            emb = _emb(i, L).to("cuda", torch.bfloat16)
            cap.reset()
            ref = _eager(lm, emb).cpu()
            ref_acts = cap.collect()
            cap.reset()
            got = dec.generate(emb).cpu()
            assert cap.passes == 7
            assert torch.equal(got, ref)
            np.testing.assert_array_equal(cap.collect(), ref_acts)
    assert dec.n_captures == 2 + 6 + 6   # two prefix lengths; one-token graphs per position


@cuda
def test_cuda_graphs_batched_rows_equal_batched_eager_and_split_capture():
    """batch_size 4 with CUDA graphs, float32: 4 rows and then 3 (a filler row) give the tokens
    and per-row captures of eager ``generate`` on the same rows (a batch of the same size), and
    each row's tokens equal its own single-row decode."""
    lm = _lm(seed=5).to("cuda", torch.float32)
    lm.generation_config.eos_token_id = None
    dec = FastActionDecoder(lm, 7, max_prefix_len=40, batch_size=4)
    assert dec.use_cuda_graphs
    with ActivationCapture(lm.model.layers, "all") as cap:
        for n_rows, seed in ((4, 0), (3, 10), (4, 20)):
            emb = torch.cat([_emb(seed + i, 18) for i in range(n_rows)]).to("cuda")
            cap.reset()
            got = dec.generate(emb).cpu()
            assert cap.passes == 7 and got.shape == (n_rows, 7)
            rows = cap.collect_rows(range(n_rows))
            for i in range(n_rows):
                cap.reset()
                assert torch.equal(got[i:i + 1], _eager(lm, emb[i:i + 1]).cpu()), (n_rows, i)
                np.testing.assert_allclose(rows[i].astype(np.float32), cap.collect().astype(np.float32),
                                           rtol=0, atol=2e-3)
