"""Per-environment batched act (``Policy.act_envs``): B rows, each with its own image,
instruction and state, decoded together, must give each row what its own ``act`` gives (same
greedy tokens and actions), and the activation capture split per row must equal the row's own
capture. Mini-VLA (image-only and proprio) and the tiny OpenVLA checkpoint (eager and fast
decode), on the CPU in float32; prompts of different length exercise the left padding."""
from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from earlywarn.policies.base import Policy, check_env_rows
from earlywarn.policies.batching import left_pad, length_groups, positions
from earlywarn.policies.capture import ActivationCapture
from earlywarn.policies.minivla.policy import MiniVLA, MiniVLAConfig, ProprioNorm
from earlywarn.policies.minivla.tokenizer import ProjectTokenizer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_openvla.build import build_tiny_checkpoint  # noqa: E402

INSTRS = ["put both the alphabet soup and the tomato sauce in the basket", "pick up the book",
          "turn on the stove and put the moka pot on it"]
SMALL = MiniVLAConfig(image_size=64, enc_channels=(16, 16, 32, 32), hidden=64, intermediate=128,
                      layers=3, heads=4)
B = 5
ATOL = 2e-3    # float16 captures: batched vs single-row matmuls differ by float32 rounding only


def _rows(seed, size, n=B):
    r = np.random.default_rng(seed)
    return r.integers(0, 256, (n, size, size, 3), dtype=np.uint8), [INSTRS[i % 3] for i in range(n)]


def _states(seed, n=B):
    r = np.random.default_rng(seed)
    return [np.concatenate([r.normal(0, 0.1, 3) + [0, 0, 0.9], r.normal(0, 0.5, 6), r.uniform(0, 0.04, 2)])
            .astype(np.float32) for _ in range(n)]


def _per_row(pol, cap, images, instrs, states):
    """Each row alone: (actions (B, 7), captures (B, L, d), passes per row)."""
    acts, caps, passes = [], [], []
    for i in range(len(images)):
        cap.reset()
        acts.append(pol.act(images[i], instrs[i], None if states is None else states[i]))
        caps.append(cap.collect())
        passes.append(cap.passes)
    return np.stack(acts), np.stack(caps), passes


@pytest.fixture(scope="module", params=[False, True], ids=["image", "proprio"])
def mini(request):
    torch.set_num_threads(1)
    cfg = MiniVLAConfig(**{**SMALL.__dict__, "proprio": request.param})
    p = MiniVLA.build_untrained(seed=3, cfg=cfg, tokenizer=ProjectTokenizer(INSTRS))
    if request.param:
        p.proprio_norm = ProprioNorm([0.0, 0.0, 0.9] + [0.0] * 6 + [0.02, 0.02], [0.1] * 3 + [0.5] * 6 + [0.01, 0.01])
    return p


def test_prompts_differ_in_length(mini):
    lengths = {mini.prompt_tensor(s).shape[1] for s in INSTRS}
    assert len(lengths) == 3      # otherwise the padding below would not be exercised


def test_minivla_act_envs_equals_per_row_act_and_capture(mini):
    images, instrs = _rows(0, 64)
    states = _states(1) if mini.uses_state else None
    with ActivationCapture(mini.decoder_layers(), "all") as cap:
        actions, acts = mini.act_envs(images, instrs, states, capture=cap)
        assert cap.passes == 7
        ref_a, ref_c, passes = _per_row(mini, cap, images, instrs, states)
    assert passes == [7] * B
    assert actions.shape == (B, 7) and actions.dtype == np.float64
    np.testing.assert_array_equal(actions, ref_a)
    assert acts.shape == (B, 3, 128) and acts.dtype == np.float16
    np.testing.assert_allclose(acts.astype(np.float32), ref_c.astype(np.float32), rtol=0, atol=ATOL)
    # the rows really differ (a split that returned row 0 B times would fail above, but check)
    assert np.abs(acts[0].astype(np.float32) - acts[1].astype(np.float32)).max() > 1e-2


def test_minivla_padded_decode_tokens_equal_single_rows_and_mask_is_needed(mini):
    images, instrs = _rows(2, 64)
    states = _states(3) if mini.uses_state else None
    img = torch.from_numpy(images)
    prop = mini._proprio_tensor(np.stack(states), B) if states is not None else None
    rows = mini.model.prefix_rows(img, [mini.prompt_tensor(s) for s in instrs], prop)
    x, mask = left_pad(rows)
    assert mask is not None and mask.shape == x.shape[:2]
    ids, logits = mini.model.decode_prefix(x, mask, return_logits=True)
    for i in range(B):
        one = mini.act_tokens(images[i], instrs[i], None if states is None else states[i])
        np.testing.assert_array_equal(ids[i].numpy(), one)
    # without the mask (padding attended, positions shifted) the padded rows decode otherwise
    _, wrong = mini.model.decode_prefix(x, None, return_logits=True)
    padded = [i for i in range(B) if not bool(mask[i].all())]
    assert padded and all((wrong[i] - logits[i]).abs().max() > 1e-3 for i in padded)


def test_base_default_act_envs_is_the_per_row_loop(mini):
    images, instrs = _rows(4, 64, n=3)
    states = _states(5, n=3) if mini.uses_state else None
    with ActivationCapture(mini.decoder_layers(), [0, 2]) as cap:
        a, acts = Policy.act_envs(mini, images, instrs, states, capture=cap)
        ref_a, ref_c, _ = _per_row(mini, cap, images, instrs, states)
    np.testing.assert_array_equal(a, ref_a)
    np.testing.assert_array_equal(acts, ref_c)
    assert Policy.act_envs(mini, images, instrs, states)[1] is None


def test_minivla_frontend_is_picklable_and_matches_the_policy(mini):
    fe = pickle.loads(pickle.dumps(mini.frontend()))
    raw = np.random.default_rng(6).integers(0, 256, (96, 96, 3), dtype=np.uint8)
    np.testing.assert_array_equal(fe.prepare(raw), mini.prepare(raw))
    assert fe.image_size == mini.image_size and fe.uses_state == mini.uses_state
    obs = {"robot0_eef_pos": np.array([0.1, 0.2, 0.9]), "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
           "robot0_gripper_qpos": np.array([0.02, -0.02])}
    if mini.uses_state:
        np.testing.assert_array_equal(fe.state_from_obs(obs), mini.state_from_obs(obs))
    else:
        assert fe.state_from_obs(obs) is None


def test_row_checks_are_one_line_errors(mini):
    images, instrs = _rows(7, 64, n=2)
    with pytest.raises(ValueError, match="2 images but 1 instructions"):
        check_env_rows(images, instrs[:1])
    with pytest.raises(ValueError, match="2 images but 3 states"):
        check_env_rows(images, instrs, [None] * 3)
    with pytest.raises(ValueError, match=r"images must be \(B, 64, 64, 3\)"):
        mini.act_envs(np.zeros((2, 32, 32, 3), np.uint8), instrs)
    if mini.uses_state:
        with pytest.raises(ValueError, match="needs a state for every row"):
            mini.act_envs(images, instrs, [_states(0, 1)[0], None])


# ---------------------------------------------------------------------------------------
# capture split
# ---------------------------------------------------------------------------------------
def test_collect_rows_selects_rows_and_averages_real_positions_only(mini):
    """A last pass of several positions with left padding: each row's mean over its own real
    positions (recorded independently by a forward hook on the MLP)."""
    lm = mini.model.language_model
    seen = {}

    def hook(mod, args, out):
        x = args[0]
        seen[0] = (mod.act_fn(mod.gate_proj(x)) * mod.up_proj(x)).detach().float()

    h = lm.model.layers[1].mlp.register_forward_hook(hook)
    g = torch.Generator().manual_seed(0)
    x = torch.randn((3, 6, SMALL.hidden), generator=g)
    valid = torch.tensor([[0, 0, 1, 1, 1, 1], [1] * 6, [0, 0, 0, 0, 0, 1]])
    try:
        with ActivationCapture(mini.decoder_layers(), [1]) as cap, torch.no_grad():
            lm(inputs_embeds=x, attention_mask=valid, position_ids=positions(valid))
            got = cap.collect_rows(rows=[2, 0], valid=valid)
            allpos = cap.collect_rows()
            with pytest.raises(IndexError, match="outside the last pass's batch of 3"):
                cap.collect_rows(rows=[3])
            with pytest.raises(ValueError, match=r"valid mask of shape \(3, 5\)"):
                cap.collect_rows(valid=valid[:, :5])
    finally:
        h.remove()
    ref = seen[0]
    assert got.shape == (2, 1, 128) and got.dtype == np.float16
    for k, r in enumerate([2, 0]):
        m = valid[r].bool()
        want = ref[r][m].mean(0).half().float().numpy()
        np.testing.assert_allclose(got[k, 0].astype(np.float32), want, rtol=0, atol=1e-3)
    np.testing.assert_allclose(allpos[:, 0].astype(np.float32), ref.mean(1).half().float().numpy(), atol=1e-3)
    # the padding positions would change row 2's mean: the mask is what the test checks
    assert np.abs(ref[2].mean(0).numpy() - ref[2][valid[2].bool()].mean(0).numpy()).max() > 1e-2


def test_collect_rows_of_row_zero_equals_collect(mini):
    images, instrs = _rows(8, 64, n=3)
    states = _states(9, n=3) if mini.uses_state else None
    with ActivationCapture(mini.decoder_layers(), "all") as cap:
        mini.act_envs(images, instrs, states, capture=cap)
        np.testing.assert_array_equal(cap.collect_rows([0])[0], cap.collect())


def test_batching_helpers():
    a, b = torch.ones((1, 2, 4)), torch.full((1, 4, 4), 2.0)
    x, mask = left_pad([a, b])
    assert x.shape == (2, 4, 4) and mask.tolist() == [[0, 0, 1, 1], [1, 1, 1, 1]]
    assert (x[0, :2] == 0).all() and (x[0, 2:] == 1).all() and (x[1] == 2).all()
    assert positions(mask).tolist() == [[0, 0, 0, 1], [0, 1, 2, 3]]
    x, mask = left_pad([b, b])
    assert mask is None and x.shape == (2, 4, 4)
    assert length_groups([5, 3, 5, 4, 3]) == [(5, [0, 2]), (3, [1, 4]), (4, [3])]


# ---------------------------------------------------------------------------------------
# tiny OpenVLA
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ovla_ckpt(tmp_path_factory):
    return build_tiny_checkpoint(tmp_path_factory.mktemp("ovla") / "tiny_openvla_envs", seed=0, layers=3,
                                 intermediate=128)


@pytest.mark.parametrize("decode", ["eager", "fast"])
def test_openvla_act_envs_equals_per_row_act_and_capture(ovla_ckpt, decode):
    from earlywarn.policies.openvla.policy import OpenVLA

    torch.set_num_threads(1)
    pol = OpenVLA.load(ovla_ckpt, device="cpu", dtype="float32", decode=decode)
    images, instrs = _rows(10, 224)
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        toks, acts = pol.act_tokens_envs(images, instrs, capture=cap)
        actions, _ = pol.act_envs(images, instrs)
        ref_t = []
        for i in range(B):
            cap.reset()
            ref_t.append(pol.act_tokens(images[i], instrs[i]))
            np.testing.assert_allclose(acts[i].astype(np.float32), cap.collect().astype(np.float32),
                                       rtol=0, atol=ATOL)
            assert cap.passes == 7
    np.testing.assert_array_equal(toks, np.stack(ref_t))
    np.testing.assert_array_equal(actions, np.stack([pol.act(images[i], instrs[i]) for i in range(B)]))
    assert acts.shape == (B, 3, 128) and acts.dtype == np.float16
    assert len({tuple(t) for t in toks}) > 1
    if decode == "fast":     # 3 prompt lengths → 3 groups, the largest of 2 rows
        assert pol._fast_batch.batch_size == 2
    # the frontend (what env workers run): prepare, and encode = crop + processor; the policy
    # decodes encoded rows to the same tokens (the pickled encoder reloads the processor)
    blob = pickle.dumps(pol.frontend())
    assert len(blob) < 20_000        # the processor is not pickled: the worker loads it from the checkpoint
    fe = pickle.loads(blob)
    raw = np.random.default_rng(11).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    np.testing.assert_array_equal(fe.prepare(raw), pol.prepare(raw))
    assert not fe.uses_state and fe.encode_fn is not None
    enc = [fe.encode_fn(images[i], instrs[i], None) for i in range(B)]
    assert all(set(e) == {"input_ids", "attention_mask", "pixel_values"} for e in enc)
    a2, _ = pol.act_encoded(enc)
    np.testing.assert_array_equal(pol.last_tokens, toks)
    np.testing.assert_array_equal(a2, actions)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("decode", ["eager", "fast"])
def test_cuda_encoded_rows_equal_device_rows_bit_for_bit(ovla_ckpt, decode):
    """bf16 on the GPU: rows encoded by the frontend (numpy, what env workers send; their pixels
    are staged in one reused page-locked buffer and copied once) give the same tokens and
    bit-identical captured rows as the same rows moved to the device one by one
    (:meth:`OpenVLA.inputs`), batch after batch (the staging buffer is reused)."""
    from earlywarn.policies.openvla.policy import OpenVLA

    pol = OpenVLA.load(ovla_ckpt, device="cuda", dtype="bfloat16", decode=decode)
    fe = pol.frontend()
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        got, ref = [], []
        batches = [_rows(seed, 224) for seed in (20, 21, 22)]
        for images, instrs in batches:        # back to back through the staging buffer
            got.append(pol.act_tokens_encoded([fe.encode_fn(images[i], instrs[i], None) for i in range(B)], cap))
        for images, instrs in batches:
            ref.append(pol.act_tokens_envs(images, instrs, cap))
    assert len(pol._pinned) == 1
    for (tg, ag), (tr, ar) in zip(got, ref):
        np.testing.assert_array_equal(tg, tr)
        np.testing.assert_array_equal(ag, ar)
    assert not np.array_equal(got[0][1], got[1][1])
