"""Action disagreement: which shards compute it (collections.<name>.disagreement), and the one
batched decode that gives the executed action and the extra samples (mini-VLA, real weights
of the committed checkpoint when present)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers_rollout import REPO, tiny_config, tiny_policy

from earlywarn.collect.disagreement import disagreement_score, noisy_copies
from earlywarn.collect.job import disagreement_shifts, shard_config
from earlywarn.collect.shifts import STREAM_DISAGREEMENT, shift_rng
from earlywarn.policies.base import Policy
from earlywarn.policies.capture import ActivationCapture

INSTR = "put both the alphabet soup and the tomato sauce in the basket"


def _cfg(**cols):
    base = {"main": {"seed": 7, "resets": [0, 2], "shifts": ["clean", "occlusion"]},
            "test": {"seed": 8, "resets": [2, 4], "shifts": ["clean", "occlusion", "jitter"]},
            "calib": {"seed": 9, "resets": [4, 5], "shifts": ["clean"]}}
    for k, v in cols.items():
        base[k]["disagreement"] = v
    return tiny_config(over={"collections": base, "protocols": {
        "matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"},
        "heldout": {"fit": "main", "calibrate": "calib", "evaluate": "test"}}})


def test_auto_is_the_fit_shift_of_evaluated_collections():
    from earlywarn.config import ConfigError
    cfg = _cfg()
    assert disagreement_shifts(cfg, "main") == ["occlusion"]
    assert disagreement_shifts(cfg, "test") == ["occlusion"]
    assert disagreement_shifts(cfg, "calib") == []              # no protocol evaluates on it
    cfg = _cfg(test=["jitter", "clean"], main=[])
    assert disagreement_shifts(cfg, "test") == ["clean", "jitter"] and disagreement_shifts(cfg, "main") == []
    cfg["disagreement"]["enabled"] = False
    assert disagreement_shifts(cfg, "test") == []
    with pytest.raises(ConfigError, match=r"^config: collections.calib.disagreement has 'occlusion', which "
                                          r"the collection does not record \(allowed values: auto, or some of clean\)"):
        disagreement_shifts(_cfg(calib=["occlusion"]), "calib")


def test_shard_config_resolves_per_shard():
    cfg = _cfg()
    assert shard_config(cfg, "occlusion", 7)["disagreement"]["enabled"] is True
    assert shard_config(cfg, "clean", 7)["disagreement"]["enabled"] is False
    assert shard_config(cfg, "clean", 9)["disagreement"]["enabled"] is False
    assert shard_config(cfg)["disagreement"]["enabled"] is True          # unresolved: the config's
    assert "collections" not in shard_config(cfg, "occlusion", 8)       # offline keys stay out


@pytest.fixture(scope="module")
def policies():
    torch.set_num_threads(1)
    out = {"tiny": tiny_policy(0)}
    ckpt = REPO / "resources" / "minivla" / "policy.pt"
    if ckpt.exists():
        from earlywarn.policies.minivla.policy import MiniVLA
        out["committed"] = MiniVLA.load(ckpt)
    return out


def _inputs(pol, n, seed=0):
    """``n`` (image, state) pairs: smooth random images with a bright square, random states."""
    rng = np.random.default_rng(seed)
    S = pol.image_size
    for _ in range(n):
        base = rng.integers(0, 256, (S // 8, S // 8, 3)).repeat(8, 0).repeat(8, 1).astype(np.uint8)
        y, x = rng.integers(0, S - 20, 2)
        base[y:y + 20, x:x + 20] = 255
        yield base, (rng.normal(size=11).astype(np.float32) if pol.uses_state else None)


@pytest.mark.parametrize("name", ["tiny", "committed"])
def test_batched_step_executes_act_and_captures_row_0(policies, name):
    """act_with_samples (one batched decode of 1 + 3 images) executes exactly the action of an
    unbatched act on every input; its samples are the actions the noisy copies get on their
    own; the captured activations are the own image's (to fp16 rounding of the batched
    matmuls), not a noisy copy's. The base-class path (act_batch, then act) is bit-exact."""
    if name not in policies:
        pytest.skip("no committed checkpoint")
    pol = policies[name]
    worst_batched = worst_other = 0.0
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        for i, (img, st) in enumerate(_inputs(pol, 12)):
            noisy = noisy_copies(img, 3, 5.1, shift_rng(7, 4, i, 0, STREAM_DISAGREEMENT))
            cap.reset()
            ref = pol.act(img, INSTR, st)
            ref_acts = cap.collect()
            cap.reset()
            action, extra = pol.act_with_samples(img, noisy, INSTR, st)
            acts = cap.collect()
            assert action.shape == (7,) and extra.shape == (3, 7)
            assert np.array_equal(action, ref)
            assert np.array_equal(extra, np.stack([pol.act(im, INSTR, st) for im in noisy]))
            cap.reset()
            pol.act(noisy[0], INSTR, st)
            other = cap.collect()
            scale = np.abs(ref_acts.astype(np.float32)).max()
            worst_batched = max(worst_batched, np.abs(acts.astype(np.float32) - ref_acts).max() / scale)
            worst_other = max(worst_other, np.abs(other.astype(np.float32) - ref_acts).max() / scale)
            # the default (per-image) implementation: bit-exact, capture holds the own image
            cap.reset()
            a2, e2 = Policy.act_with_samples(pol, img, noisy, INSTR, st)
            assert np.array_equal(a2, ref) and np.array_equal(cap.collect(), ref_acts)
            assert np.array_equal(e2, extra) and np.isfinite(disagreement_score(extra))
    assert worst_batched < 1e-2 < worst_other
