"""The ``openvla`` backend on a tiny OpenVLA-shaped checkpoint (CPU, a few seconds).

Real OpenVLA-7B weights cannot be fetched here. ``tests/tiny_openvla/build.py`` writes a tiny
Hugging Face checkpoint directory with remote code (config + model + processor) beside its
``config.json`` — the layout of the real ``openvla-7b-finetuned-libero-10`` directory — and the
backend loads it through its real code path: ``AutoModelForVision2Seq.from_pretrained(...,
trust_remote_code=True)`` + ``AutoProcessor``, with the module path
``language_model.model.layers[i].mlp.down_proj`` (a transformers ``LlamaForCausalLM``).

The image pipeline is checked against independent computations (Pillow for rotation/JPEG
and bilinear sampling, a float64 Lanczos written here, analytic crop geometry), and the
decoding against a no-cache greedy loop written here.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from earlywarn.policies.capture import ActivationCapture
from earlywarn.policies.openvla import policy as ov
from earlywarn.policies.openvla.policy import OpenVLA, OpenVLAError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_openvla.build import BASE_VOCAB, build_tiny_checkpoint, norm_stats_entry  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
INSTR = "Put both the alphabet soup and the tomato sauce in the basket"
N_LAYERS, D_MLP = 3, 128


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return build_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_openvla_a", seed=0,
                                 layers=N_LAYERS, intermediate=D_MLP)


@pytest.fixture(scope="module")
def pol(ckpt):
    torch.set_num_threads(1)
    return OpenVLA.load(ckpt, device="cpu", dtype="float32")


def _smooth(seed, size=256):
    """A camera-like (smooth) random image."""
    base = np.random.default_rng(seed).integers(0, 256, size=(size // 8, size // 8, 3), dtype=np.uint8)
    return np.array(Image.fromarray(base).resize((size, size), Image.Resampling.BICUBIC))


def _noise(seed, size=224):
    return np.random.default_rng(seed).integers(0, 256, size=(size, size, 3), dtype=np.uint8)


# ---------------------------------------------------------------------------------------
# independent references
# ---------------------------------------------------------------------------------------
def _lanczos_float64(x, out):
    """Separable antialiased Lanczos-3, half-pixel centres, float64, one rounding at the end."""
    x = x.astype(np.float64)

    def mat(n_in, n_out):
        sc = n_in / n_out
        fs = max(sc, 1.0)
        m = np.zeros((n_out, n_in))
        for i in range(n_out):
            c = (i + 0.5) * sc
            j = np.arange(int(np.floor(c - 3 * fs)) - 1, int(np.ceil(c + 3 * fs)) + 2)
            j = j[(j >= 0) & (j < n_in)]
            t = (j + 0.5 - c) / fs
            w = np.sinc(t) * np.sinc(t / 3) * (np.abs(t) < 3)
            m[i, j] = w / w.sum()
        return m

    y = np.einsum("ij,jkc->ikc", mat(x.shape[0], out), x)
    y = np.einsum("kj,ijc->ikc", mat(x.shape[1], out), y)
    return np.clip(np.rint(y), 0, 255).astype(np.uint8)


def _crop_pil(img, crop_scale=0.9):
    """The centre crop as a Pillow affine bilinear transform (upstream's sampling grid)."""
    H = img.shape[0]
    side = float(np.sqrt(np.float32(crop_scale)))
    s = side * (H - 1) / (224 - 1)
    c = (1 - side) / 2 * (H - 1) + 0.5 - 0.5 * s
    return np.asarray(Image.fromarray(img).transform((224, 224), Image.Transform.AFFINE, (s, 0, c, 0, s, c),
                                                     resample=Image.Resampling.BILINEAR))


def _pil_rot_jpeg(raw, quality=95):
    buf = __import__("io").BytesIO()
    Image.fromarray(raw).rotate(180).save(buf, format="JPEG", quality=quality)
    return np.asarray(Image.open(buf).convert("RGB"))


# ---------------------------------------------------------------------------------------
# image pipeline
# ---------------------------------------------------------------------------------------
def test_rotation_and_jpeg_match_pillow_reference():
    raw = _smooth(1)
    raw[:40, :40] = 255                       # bright block at the raw top-left ...
    out = ov.jpeg_round_trip(ov.rotate180(raw))
    assert np.array_equal(out, _pil_rot_jpeg(raw, 95))
    assert out[-20:, -20:].min() > 240        # ... ends up bottom-right (180° rotation)
    assert not np.array_equal(out, raw[::-1, ::-1])            # the JPEG round trip happened
    assert not np.array_equal(out, _pil_rot_jpeg(raw, 75))     # at quality 95
    assert np.abs(out.astype(int) - raw[::-1, ::-1].astype(int)).mean() < 3


def test_lanczos_matches_float_reference_and_pillow_on_smooth_images():
    for img in (_smooth(2), _noise(3, 256)):
        ours = ov.lanczos_resize(img, 224)
        assert ours.shape == (224, 224, 3) and ours.dtype == np.uint8
        d = np.abs(ours.astype(int) - _lanczos_float64(img, 224).astype(int))
        assert d.max() <= 1 and (d > 0).mean() < 2e-3       # rounding ties only
    smooth = _smooth(4)
    pil = np.asarray(Image.fromarray(smooth).resize((224, 224), Image.Resampling.LANCZOS))
    assert np.abs(ov.lanczos_resize(smooth).astype(int) - pil.astype(int)).max() <= 1


def test_prepare_is_rotation_jpeg_lanczos(pol):
    raw = _smooth(5)
    out = pol.prepare(raw)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert np.array_equal(out, ov.lanczos_resize(_pil_rot_jpeg(raw), 224))


def test_center_crop_matches_pillow_bilinear_and_geometry():
    for img in (_noise(6), ov.lanczos_resize(_smooth(7))):
        ours = ov.center_crop_resize(img, 0.9)
        assert ours.shape == (224, 224, 3)
        assert np.abs(ours.astype(int) - _crop_pil(img).astype(int)).max() <= 1  # TF truncates, PIL rounds
    # side x sqrt(0.9): the box starts at (1 - sqrt(0.9)) / 2 * 223 = 5.72 px from each edge, so
    # a 5-px black frame vanishes and a 6-px one leaves 72% of the row-6 white in the first row
    for width, first in ((5, 255), (6, int(0.72 * 255.5))):
        img = np.full((224, 224, 3), 255, np.uint8)
        img[:width], img[-width:], img[:, :width], img[:, -width:] = 0, 0, 0, 0
        out = ov.center_crop_resize(img, 0.9)
        assert out[112, 112, 0] == 255
        assert abs(int(out[0, 112, 0]) - first) <= 1 and abs(int(out[112, -1, 0]) - first) <= 1
    side = 224 * np.sqrt(0.9)
    assert 212 < side < 213


def test_center_crop_equals_float64_tf_formula():
    """Bilinear at y = y1 (H-1) + i (y2-y1)(H-1)/223 in float64, then TensorFlow's float → uint8
    (× 255.5, truncate): equal except within 0.02 of an integer boundary (float32 vs float64 grid)."""
    img = _noise(9)
    H = 224
    side = np.sqrt(0.9)
    pos = (1 - side) / 2 * (H - 1) + np.arange(224) * side * (H - 1) / 223
    a, lerp = np.floor(pos).astype(int), pos - np.floor(pos)
    b = np.minimum(a + 1, H - 1)
    x = img.astype(np.float64) / 255
    top = x[a][:, a] + (x[a][:, b] - x[a][:, a]) * lerp[None, :, None]
    bot = x[b][:, a] + (x[b][:, b] - x[b][:, a]) * lerp[None, :, None]
    t = (top + (bot - top) * lerp[:, None, None]) * 255.5
    ours = ov.center_crop_resize(img, 0.9).astype(int)
    frac = t - np.floor(t)
    safe = (frac > 0.02) & (frac < 0.98)        # float32 grid positions: ~0.005 level of slack
    assert safe.mean() > 0.95
    assert np.array_equal(ours[safe], np.floor(t[safe]).astype(int))


# ---------------------------------------------------------------------------------------
# prompt, tokens, actions
# ---------------------------------------------------------------------------------------
def test_prompt_text_and_appended_empty_token(pol):
    assert ov.prompt_for(INSTR) == (
        "In: What action should the robot take to put both the alphabet soup and the tomato sauce in the basket?\nOut:")
    x = pol.inputs(pol.prepare(_smooth(8)), INSTR)
    toks = pol.processor.tokenizer.convert_ids_to_tokens(x["input_ids"][0].tolist())
    text = "".join(toks[1:]).replace("▁", " ")
    assert toks[0] == "<s>" and toks[-1] == "▁"                 # BOS ... "Out:" + "▁"
    assert text == ov.prompt_for(INSTR) + " "
    assert x["attention_mask"].shape == x["input_ids"].shape and bool(x["attention_mask"].all())
    assert x["pixel_values"].shape == (1, 3, 224, 224) and x["pixel_values"].dtype == torch.float32


def test_token_bins_and_unnormalisation():
    V = 512
    centers = -1 + (2 * np.arange(255) + 1) / 255          # the 255 centres of 256 bins on [-1, 1]
    ids = np.array([V - 1, V - 2, V - 255, V - 256, 3, V, V + 10])
    got = ov.tokens_to_normalized(ids, V, 256)
    assert np.allclose(got, [centers[0], centers[1], centers[254], centers[254], centers[254],
                             centers[0], centers[0]])
    stats = {"q01": [-1, -2, 0, 0, 0, 0, 0], "q99": [1, 2, 4, 1, 1, 1, 1], "mask": [True] * 6 + [False]}
    x = np.array([-1, 1, 0, 0.5, -0.5, 1, 0.3])
    assert np.allclose(ov.unnormalize(x, stats), [-1, 2, 2, 0.75, 0.25, 1, 0.3])  # gripper passes
    nomask = {"q01": [0] * 7, "q99": [2] * 7}
    assert np.allclose(ov.unnormalize(np.zeros(7), nomask), np.ones(7))


def test_gripper_postprocessing():
    a = np.zeros((5, 7))
    a[:, 6] = [0.0, 0.3, 0.7, 1.0, 0.501]
    a[:, 0] = 0.123
    out = ov.postprocess_gripper(a)
    # [0,1] → [-1,1] → sign → × -1 : "closed" (0) becomes +1 (close in LIBERO), 1 becomes -1 (open)
    assert out[:, 6].tolist() == [1.0, 1.0, -1.0, -1.0, -1.0]
    assert np.allclose(out[:, 0], 0.123) and a[0, 6] == 0.0      # input untouched


def test_act_is_tokens_through_unnorm_and_gripper(pol, ckpt):
    stats = json.loads((ckpt / "config.json").read_text())["norm_stats"]["libero_10"]["action"]
    centers = -1 + (2 * np.arange(255) + 1) / 255
    for seed in range(3):
        img = pol.prepare(_smooth(10 + seed))
        ids = pol.act_tokens(img, INSTR)
        assert ids.shape == (7,) and ((ids >= BASE_VOCAB - 256) & (ids < BASE_VOCAB)).all()
        norm = centers[np.clip(BASE_VOCAB - ids - 1, 0, 254)]
        q01, q99 = np.array(stats["q01"]), np.array(stats["q99"])
        exp = 0.5 * (norm + 1) * (q99 - q01) + q01
        exp[6] = -np.sign(2 * norm[6] - 1)
        a = pol.act(img, INSTR)
        assert a.dtype == np.float64 and a.shape == (7,)
        assert np.allclose(a, exp) and a[6] in (-1.0, 1.0)


def test_shift_is_applied_to_the_224_image_before_the_crop(pol):
    from earlywarn.collect.shifts import Shift

    seen = []

    class Spy:
        def __init__(self, inner):
            self.inner, self.tokenizer = inner, inner.tokenizer

        def __call__(self, text, image):
            seen.append(np.asarray(image).copy())
            return self.inner(text, image)

    canonical = pol.prepare(_smooth(20))
    shifted = Shift("occlusion", 0.35, seed=7, task=0)(canonical, 0, 5)
    assert not np.array_equal(shifted, canonical)
    inner = pol.processor
    pol.processor = Spy(inner)
    try:
        pol.act(shifted, INSTR)
        pol.act(canonical, INSTR)
    finally:
        pol.processor = inner
    assert np.array_equal(seen[0], ov.center_crop_resize(shifted))       # crop of the shifted image
    assert np.array_equal(seen[1], ov.center_crop_resize(canonical))
    assert np.array_equal(pol.last_model_image, seen[1])
    # the occluder's black square survives into the model's image (cropped, resampled)
    assert (seen[0].sum(-1) == 0).sum() > 50 * 50 and (seen[1].sum(-1) == 0).sum() == 0


# ---------------------------------------------------------------------------------------
# decoding and capture
# ---------------------------------------------------------------------------------------
def _reference_greedy(vla, x, n=7):
    """No-cache greedy loop over the full vocabulary, prefix built here as OpenVLA does:
    BOS embedding, projected patches, the rest of the prompt."""
    with torch.no_grad():
        patches = vla.projector(vla.vision_backbone(x["pixel_values"]))
        emb = vla.get_input_embeddings()
        tok = emb(x["input_ids"])
        seq = torch.cat([tok[:, :1], patches, tok[:, 1:]], dim=1)
        out = []
        for _ in range(n):
            nxt = vla.language_model(inputs_embeds=seq, use_cache=False).logits[:, -1].argmax(-1)
            out.append(int(nxt))
            seq = torch.cat([seq, emb(nxt[:, None])], dim=1)
    return np.array(out)


def test_eager_fast_and_reference_decode_agree(pol):
    prev = pol.decode
    try:
        for seed, instr in [(30, INSTR), (31, "open the top drawer of the cabinet"), (32, "turn on the stove")]:
            img = pol.prepare(_smooth(seed))
            pol.decode = "eager"
            eager = pol.act_tokens(img, instr)
            pol.decode = "fast"
            fast = pol.act_tokens(img, instr)
            ref = _reference_greedy(pol.vla, pol.inputs(img, instr))
            assert eager.tolist() == fast.tolist() == ref.tolist(), (eager, fast, ref)
    finally:
        pol.decode = prev


@pytest.mark.parametrize("decode", ["eager", "fast"])
def test_both_decodes_keep_cudnn_attention_off(pol, decode):
    """cuDNN SDPA is not bit-reproducible on an H200 (benchmarks/results/decode_determinism.md):
    every attention call of either decode runs with it disabled, and the setting is restored."""
    seen = []

    def hook(module, args, kwargs):
        seen.append((torch.backends.cuda.cudnn_sdp_enabled(), torch.backends.cuda.flash_sdp_enabled(),
                     torch.backends.cuda.math_sdp_enabled()))

    before = torch.backends.cuda.cudnn_sdp_enabled()
    hs = [layer.self_attn.register_forward_pre_hook(hook, with_kwargs=True)
          for layer in pol.vla.language_model.model.layers]
    prev = pol.decode
    try:
        pol.decode = decode
        pol.act_tokens(pol.prepare(_smooth(33)), INSTR)
    finally:
        pol.decode = prev
        for h in hs:
            h.remove()
    assert len(seen) == 7 * N_LAYERS
    assert set(seen) == {(False, True, True)}
    assert torch.backends.cuda.cudnn_sdp_enabled() == before


def test_eos_does_not_stop_decoding(pol):
    """A model whose greedy choice is EOS still yields 7 tokens, the same in both modes."""
    head = pol.vla.language_model.lm_head.weight
    saved = head.data.clone()
    prev = pol.decode
    try:
        with torch.no_grad():
            head[2] = head[BASE_VOCAB - 256:BASE_VOCAB].abs().sum(0) * 10     # EOS (id 2) wins
        img = pol.prepare(_smooth(60))
        got = {}
        for mode in ("eager", "fast"):
            pol.decode = mode
            got[mode] = pol.act_tokens(img, INSTR).tolist()
        assert got["eager"] == got["fast"] and len(got["eager"]) == 7 and got["eager"][0] == 2
        assert pol.vla.generation_config.eos_token_id == 2                # restored
    finally:
        head.data.copy_(saved)
        pol.decode = prev


@pytest.mark.parametrize("decode", ["eager", "fast"])
def test_capture_hooks_fire_on_every_layer_for_seven_passes(pol, decode):
    counts = [0] * pol.n_layers
    shapes = [[] for _ in range(pol.n_layers)]

    def counter(i):
        def hook(module, args):
            counts[i] += 1
            shapes[i].append(tuple(args[0].shape))
        return hook

    handles = [layer.mlp.down_proj.register_forward_pre_hook(counter(i))
               for i, layer in enumerate(pol.decoder_layers())]
    prev = pol.decode
    pol.decode = decode
    try:
        img = pol.prepare(_smooth(40))
        n_prompt = pol.inputs(img, INSTR)["input_ids"].shape[1]
        with ActivationCapture(pol.decoder_layers(), "all") as cap:
            cap.reset()
            pol.act(img, INSTR)
            assert cap.passes == 7
            acts = cap.collect()
    finally:
        pol.decode = prev
        for h in handles:
            h.remove()
    assert pol.n_layers == N_LAYERS and pol.mlp_dim == D_MLP
    assert counts == [7] * N_LAYERS
    prefix = n_prompt + 49                       # BOS + 49 patches + rest of the prompt
    for s in shapes:
        assert s[0] == (1, prefix, D_MLP) and s[1:] == [(1, 1, D_MLP)] * 6
    assert acts.shape == (N_LAYERS, D_MLP) and acts.dtype == np.float16 and np.isfinite(acts).all()
    # the kept activation is the last pass's (its single position)
    with ActivationCapture(pol.decoder_layers(), [N_LAYERS - 1]) as cap2:
        cap2.reset()
        pol.act(img, INSTR)
        last = cap2._last[0]
        assert tuple(last.shape) == (1, 1, D_MLP)
        assert np.allclose(cap2.collect()[0], last[0, 0].float().numpy().astype(np.float16))


def test_describe_and_digest(pol, ckpt):
    d = pol.describe()
    assert d["policy"] == "openvla" and d["n_layers"] == N_LAYERS and d["d"] == D_MLP
    assert d["unnorm_key"] == "libero_10" and d["checkpoint"] == str(Path(ckpt).resolve())
    assert d["sha256"] == ov.checkpoint_digest(Path(ckpt)) and len(d["sha256"]) == 64


# ---------------------------------------------------------------------------------------
# errors and config
# ---------------------------------------------------------------------------------------
def _one_line(err) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_transformers_version_check():
    for bad in ("4.50.0", "4.50.0.dev0", "4.51.3", "5.0.0"):
        with pytest.raises(OpenVLAError) as e:
            ov.check_transformers_version(bad)
        assert "4.50" in _one_line(e) and "4.40.1" in str(e.value)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ov.check_transformers_version("4.40.1")           # the pin: silent
    with pytest.warns(UserWarning, match="not the pinned"):
        ov.check_transformers_version("4.49.0")
    with pytest.raises(OpenVLAError):
        ov.check_transformers_version("not-a-version")


def test_load_refuses_transformers_450(ckpt, monkeypatch):
    import transformers
    monkeypatch.setattr(transformers, "__version__", "4.50.1")
    with pytest.raises(OpenVLAError) as e:
        OpenVLA.load(ckpt, device="cpu", dtype="float32")
    assert "silently ignores the image" in _one_line(e)


def test_missing_and_malformed_checkpoint_dir(tmp_path):
    with pytest.raises(OpenVLAError) as e:
        OpenVLA.load(tmp_path / "nope", device="cpu")
    assert "policy.openvla.checkpoint_dir" in _one_line(e) and "nope" in str(e.value)
    with pytest.raises(OpenVLAError) as e:
        OpenVLA.load(None, device="cpu")
    assert "policy.openvla.checkpoint_dir" in _one_line(e)
    with pytest.raises(OpenVLAError) as e:
        OpenVLA.load(tmp_path, device="cpu")
    assert "no config.json" in _one_line(e)


def test_bad_options_are_one_line_errors(ckpt):
    cases = [dict(dtype="int8"), dict(decode="slow"), dict(attn_implementation="magic"),
             dict(decode="fast", attn_implementation="eager")]
    if not torch.cuda.is_available():
        cases.append(dict(device="cuda"))
    for kw in cases:
        with pytest.raises(OpenVLAError) as e:
            OpenVLA.load(ckpt, **{"device": "cpu", "dtype": "float32", **kw})
        assert "policy.openvla." in _one_line(e), kw


def test_unknown_unnorm_key_lists_the_keys(ckpt):
    with pytest.raises(OpenVLAError) as e:
        OpenVLA.load(ckpt, unnorm_key="libero_spatial", device="cpu", dtype="float32")
    msg = _one_line(e)
    assert "policy.openvla.unnorm_key = 'libero_spatial'" in msg and "bridge_orig, libero_10" in msg


def test_no_noops_fallback_and_dataset_statistics_override(tmp_path):
    stats = {"libero_10_no_noops": norm_stats_entry(5)}
    p = build_tiny_checkpoint(tmp_path / "tiny_openvla_b", seed=1, layers=2, dataset_statistics=stats)
    pol = OpenVLA.load(p, unnorm_key="libero_10", device="cpu", dtype="float32")
    assert pol.unnorm_key == "libero_10_no_noops"              # upstream's fallback
    assert pol.stats == stats["libero_10_no_noops"]["action"]   # dataset_statistics.json wins
    assert ov.resolve_unnorm_key({"libero_10": {}}, "libero_10") == "libero_10"


def _cfg(ckpt, **over):
    from earlywarn.config import deep_merge, load_config
    base = {"policy": {"backend": "openvla",
                       "openvla": {"checkpoint_dir": str(ckpt), "device": "cpu", "dtype": "float32"}},
            "env": {"camera_size": 256}}
    return load_config(deep_merge(base, over))


def test_make_policy_builds_the_openvla_backend(ckpt):
    from earlywarn.policies import make_policy
    cfg = _cfg(ckpt)
    assert cfg["policy"]["openvla"]["decode"] == "eager"      # schema default
    pol = make_policy(cfg)
    assert isinstance(pol, OpenVLA) and pol.policy_id == "openvla" and pol.decode == "eager"
    assert pol.n_layers == N_LAYERS and pol.mlp_dim == D_MLP
    pol = make_policy(_cfg(ckpt, policy={"openvla": {"decode": "fast"}}))
    assert pol.decode == "fast"
    from earlywarn.config import ConfigError
    from earlywarn.policies import backend
    with pytest.raises(ConfigError) as e:                     # the backend's own config rule
        backend("openvla").check(_cfg(ckpt, env={"camera_size": 128}))
    assert "env.camera_size = 128" in _one_line(e)
    loose = _cfg(ckpt, env={"camera_size": 128}, policy={"openvla": {"require_camera_size": False}})
    assert isinstance(make_policy(loose), OpenVLA)
    loose["policy"]["openvla"]["require_camera_size"] = True  # make_policy checks it too
    with pytest.raises(ConfigError) as e:
        make_policy(loose)
    assert "env.camera_size = 128" in _one_line(e)


def test_config_rejects_bad_decode(ckpt):
    from earlywarn.config import ConfigError
    with pytest.raises(ConfigError) as e:
        _cfg(ckpt, policy={"openvla": {"decode": "slow"}})
    assert "policy.openvla.decode" in _one_line(e) and "eager, fast" in str(e.value)


@pytest.mark.libero
def test_snakemake_rollout_with_the_openvla_backend(ckpt, tmp_path):
    """Only the config switches the backend: the real DAG's rollout rule runs the tiny OpenVLA
    checkpoint in a real LIBERO-10 scene (256 px camera, 1 episode of 3 steps) and writes a shard
    under rollouts/openvla/ with every decoder layer's activations."""
    import yaml

    from earlywarn.traces import shard as trace
    cfg = {"policy": {"backend": "openvla",
                      "openvla": {"checkpoint_dir": str(ckpt), "device": "cpu", "dtype": "float32"}},
           "env": {"tasks": [0], "camera_size": 256, "max_steps": 3, "num_steps_wait": 1},
           "collections": {"main": {"seed": 7, "resets": [0, 1], "shifts": ["clean", "occlusion"]}},
           "protocols": {"matched_reset": {"fit": "main", "calibrate": "main", "evaluate": "main"}},
           "evaluate": {"transfer_shifts": ["occlusion"]},
           "disagreement": {"enabled": True, "samples": 1}}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    snake = Path(sys.executable).with_name("snakemake")
    target = "results/rollouts/openvla/occlusion/task0/seed7"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"))
    cmd = [str(snake), "--snakefile", str(ROOT / "Snakefile"), "--directory", str(tmp_path),
           "--configfile", str(tmp_path / "c.yaml"), "--cores", "1", target]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    sh = trace.read_shard(tmp_path / target, verify=True)
    assert list(sh.episodes["episode_id"]) == ["openvla/occlusion/t0/s7/r00"]
    assert sh.layers == list(range(N_LAYERS)) and sh.site == "mlp.down_proj"
    n = len(sh.steps)
    assert 1 <= n <= 3 and sh.activations(N_LAYERS - 1).shape == (n, D_MLP)
    assert np.isfinite(np.asarray(sh.activations(0), dtype=np.float32)).all()
    assert sh.manifest["checkpoint_sha256"] == ov.checkpoint_digest(Path(ckpt))
    assert sh.manifest["policy_info"]["policy"] == "openvla"


# ---------------------------------------------------------------------------------------
# optional: CUDA (fast decode with CUDA graphs) and OpenVLA's real remote code
# ---------------------------------------------------------------------------------------
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_fast_decode_matches_eager_with_capture(ckpt):
    """bf16 on the GPU: decode=fast (static KV cache + CUDA graphs, hooks re-fired after each
    replay) gives the eager tokens and the same captured activations, 50 random prompts."""
    pol = OpenVLA.load(ckpt, device="cuda", dtype="bfloat16")
    instrs = ["put both the alphabet soup and the tomato sauce in the basket", "turn on the stove",
              "open the top drawer and put the bowl inside", "pick up the book and place it in the back"]
    rng = np.random.default_rng(0)
    n_diff = 0
    with ActivationCapture(pol.decoder_layers(), "all") as cap:
        for k in range(50):
            img = pol.prepare(_smooth(int(rng.integers(1 << 30))))
            instr = instrs[k % len(instrs)]
            out = {}
            for mode in ("eager", "fast"):
                pol.decode = mode
                cap.reset()
                out[mode] = (pol.act_tokens(img, instr), cap.passes, cap.collect())
            assert out["eager"][1] == out["fast"][1] == 7
            assert out["eager"][0].tolist() == out["fast"][0].tolist(), k
            n_diff += int(not np.array_equal(out["eager"][2], out["fast"][2]))
            assert np.allclose(out["eager"][2].astype(np.float32), out["fast"][2].astype(np.float32),
                               atol=5e-2, rtol=5e-2)
    print(f"activations bitwise different in {n_diff}/50 steps")
    # as in a rollout job (run_shard turns deterministic algorithms on, warn_only)
    was = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        pol2 = OpenVLA.load(ckpt, device="cuda", dtype="bfloat16", decode="fast")
        for k in range(5):
            img = pol2.prepare(_smooth(100 + k))
            fast = pol2.act_tokens(img, instrs[k % len(instrs)])
            pol2.decode = "eager"
            assert pol2.act_tokens(img, instrs[k % len(instrs)]).tolist() == fast.tolist()
            pol2.decode = "fast"
    finally:
        torch.use_deterministic_algorithms(was)


def _prismatic_code_dir():
    d = os.environ.get("EARLYWARN_PRISMATIC_HF")
    if not d:
        pytest.skip("set EARLYWARN_PRISMATIC_HF to a directory with OpenVLA's *_prismatic.py files")
    try:
        import timm  # noqa: F401
        import torchvision  # noqa: F401
    except Exception as e:  # pragma: no cover - depends on the machine
        pytest.skip(f"OpenVLA's remote code needs timm and torchvision ({e})")
    return Path(d)


def test_real_prismatic_remote_code_act_equals_predict_action(tmp_path):
    """With OpenVLA's own modeling/processing code (random weights, tiny decoder), the backend's
    action equals upstream's ``predict_action(..., do_sample=False)`` + gripper post-processing
    on the cropped image, and decode=fast gives the same tokens."""
    from tiny_openvla.prismatic import build_prismatic_checkpoint

    code = _prismatic_code_dir()
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    dtype = "bfloat16" if dev == "cuda" else "float32"
    p = build_prismatic_checkpoint(tmp_path / "tiny_prismatic", code, seed=0)
    pol = OpenVLA.load(p, device=dev, dtype=dtype)
    assert pol.unnorm_key == "libero_10_no_noops" and pol.empty_token_id == 29871
    assert type(pol.vla).__name__ == "OpenVLAForActionPrediction"
    for seed in range(4):
        img = pol.prepare(_smooth(50 + seed))
        pol.decode = "eager"
        ids = pol.act_tokens(img, INSTR)
        a = pol.tokens_to_action(ids)
        enc = pol.processor(ov.prompt_for(INSTR), Image.fromarray(ov.center_crop_resize(img)))
        enc = enc.to(dev, dtype=getattr(torch, dtype))
        with torch.no_grad():
            raw = pol.vla.predict_action(**enc, unnorm_key=pol.unnorm_key, do_sample=False)
        assert np.allclose(a, ov.postprocess_gripper(raw)), (a, raw)
        pol.decode = "fast"
        assert pol.act_tokens(img, INSTR).tolist() == ids.tolist()
