"""The ``openvla`` backend: OpenVLA-7B (``openvla/openvla-7b-finetuned-libero-10``) from a LOCAL
checkpoint directory, with the upstream LIBERO evaluation's image pipeline, prompt, decoding
and action post-processing (openvla/openvla, ``experiments/robot/libero`` and
``prismatic/extern/hf/modeling_prismatic.py``; read to learn the API, not copied).

Per control step (``earlywarn.collect.rollout``)::

    canonical = policy.prepare(raw)     # rot 180° → JPEG q95 round trip → 224 lanczos (uint8)
    canonical = shift(canonical)        # the study's shifts act on this 224 image
    action    = policy.act(canonical, instruction)
        # centre crop of area 0.9 (side × √0.9), resized back to 224 (TF crop_and_resize)
        # processor(prompt, crop) → input_ids (+ the "▁" token predict_action appends), pixels
        # greedy decode of 7 tokens with the KV cache: prefill + 6 one-token passes = 7 passes
        #   decode=eager: the model's own ``generate`` (what ``predict_action`` calls)
        #   decode=fast : earlywarn.policies.openvla.fastdecode (static KV cache; CUDA graphs on a GPU)
        # tokens → 255 bin centres → un-normalised with norm_stats[unnorm_key] (q01/q99, mask)
        # gripper: [0, 1] → [-1, 1], sign, × -1   (LIBERO: -1 opens)

Fidelity to upstream, step by step:

* rotation, prompt, ``unnorm_key`` fallback (``<key>_no_noops``), token → bin mapping
  (``vocab_size - id - 1`` clipped to the 255 centres of ``linspace(-1, 1, n_action_bins)``,
  with ``vocab_size = text_config.vocab_size - pad_to_multiple_of``), mask-aware
  un-normalisation and the gripper post-processing are the same arithmetic as upstream.
* JPEG: upstream encodes with ``tf.image.encode_jpeg`` (defaults: quality 95, 4:2:0 chroma
  subsampling, accurate integer DCT) and decodes with ``tf.io.decode_image`` (libjpeg's
  *fast* integer IDCT, ``JDCT_IFAST``, fancy upsampling). Here Pillow encodes with the same
  settings (quality 95, 4:2:0, standard IJG tables) but decodes with libjpeg's accurate IDCT
  (``JDCT_ISLOW``): Pillow has no public switch for IFAST with fancy upsampling. Decoded
  pixels can therefore differ from TensorFlow's by a few intensity levels (not measured here:
  TensorFlow is not part of this stack).
* Resize: upstream ``tf.image.resize(method="lanczos3", antialias=True)`` on the uint8 values
  as float32, then ``round``/``clip``/``uint8``. :func:`lanczos_resize` re-implements that
  arithmetic in float32 numpy (same kernel with its x→0 limit, same spans and weight
  normalisation, rows then columns with no rounding in between, round half to even). Pillow's
  ``LANCZOS`` is NOT used: it rounds and clips to uint8 between its two passes, which differs
  from TensorFlow by up to ~37 levels on high-contrast detail (measured on uniform noise;
  ±1 on smooth images). Against an independent float64 implementation the result differs
  by at most 1 level on < 0.1% of pixels (rounding ties; tests/test_openvla.py).
* Centre crop: upstream ``tf.image.crop_and_resize`` (bilinear, box ``[(1-√0.9)/2,
  (1+√0.9)/2]`` in normalised coordinates, sample ``y = y1·(H-1) + i·(y2-y1)·(H-1)/(223)``)
  on ``uint8/255`` floats, then ``convert_image_dtype`` back (``x·255.5`` truncated). That is
  re-implemented exactly, in float32 numpy (:func:`center_crop_resize`).
* The processor resizes the 224 crop to 224 (a no-op) and normalises it, as upstream.
* EOS does not stop decoding: all 7 tokens are always produced (the eager ``generate`` runs
  with the model's ``generation_config.eos_token_id`` cleared for the call; fastdecode never
  stops). Upstream would stop at an EOS and then decode prompt tokens as actions; the two
  differ only in a step where the policy's argmax is EOS.

Hooks: the capture code's forward pre-hooks on ``language_model.model.layers[i].mlp.down_proj``
fire on each of the 7 passes in both decode modes (fastdecode re-fires them after each CUDA
graph replay).

Version trap: transformers >= 4.50 makes OpenVLA ignore the image (constant actions); loading
refuses it with a one-line error. Versions other than the pinned 4.40.1 below 4.50 load with a
warning, as upstream's own check does.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import logging
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

from earlywarn.policies.base import Policy

log = logging.getLogger("earlywarn.policies.openvla.policy")

PINNED_TRANSFORMERS = "4.40.1"
BROKEN_TRANSFORMERS = (4, 50)        # first release where OpenVLA silently drops the image
IMAGE_SIZE = 224                     # OpenVLA's input side
CAMERA_SIZE = 256                    # upstream renders agentview at 256 x 256
JPEG_QUALITY = 95                    # tf.image.encode_jpeg's default quality
CROP_SCALE = 0.9                     # area of the centre crop
N_ACTION = 7
PROMPT = "In: What action should the robot take to {}?\nOut:"
#: the SentencePiece "▁" token that predict_action appends after "Out:" (29871 for Llama-2)
EMPTY_TOKEN = "▁"
DTYPES = ("bfloat16", "float16", "float32")
DECODES = ("eager", "fast")
ATTN_IMPLEMENTATIONS = ("sdpa", "eager", "flash_attention_2")


class OpenVLAError(ValueError):
    """Bad input to the OpenVLA backend; ``str(err)`` is one line naming the config key."""


# ---------------------------------------------------------------------------------------
# version check
# ---------------------------------------------------------------------------------------
def check_transformers_version(version: str) -> None:
    """Raise :class:`OpenVLAError` for transformers >= 4.50 (OpenVLA then ignores the image);
    warn for any other version than the pinned 4.40.1. ``version`` as ``transformers.__version__``
    (dev/rc suffixes count as their release: ``4.50.0.dev0`` is refused)."""
    from packaging.version import InvalidVersion, Version

    try:
        v = Version(version)
    except InvalidVersion:
        raise OpenVLAError(f"policy.openvla: cannot parse transformers version {version!r} "
                           f"(the pinned version is {PINNED_TRANSFORMERS})") from None
    if tuple(v.release[:2]) >= BROKEN_TRANSFORMERS:
        raise OpenVLAError(
            f"policy.openvla: transformers {version} is not allowed: with transformers >= 4.50 OpenVLA "
            f"silently ignores the image (install the pinned transformers=={PINNED_TRANSFORMERS})")
    if version != PINNED_TRANSFORMERS:
        warnings.warn(f"policy.openvla: transformers {version} is not the pinned {PINNED_TRANSFORMERS}; "
                      f"OpenVLA's actions may differ", stacklevel=2)


# ---------------------------------------------------------------------------------------
# image pipeline (pure numpy / Pillow)
# ---------------------------------------------------------------------------------------
def _check_rgb(img: np.ndarray, what: str) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"openvla: {what} must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    return img


def rotate180(raw: np.ndarray) -> np.ndarray:
    """LIBERO renders upside down: ``img[::-1, ::-1]`` (upstream's ``get_libero_image``)."""
    return np.ascontiguousarray(_check_rgb(raw, "raw image")[::-1, ::-1])


def jpeg_round_trip(img: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """Encode to JPEG (quality 95, 4:2:0 chroma subsampling, as ``tf.image.encode_jpeg``'s
    defaults) and decode back, with Pillow."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(_check_rgb(img, "image")).save(buf, format="JPEG", quality=int(quality),
                                                    subsampling="4:2:0")
    buf.seek(0)
    with Image.open(buf) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


def _lanczos3(x: np.ndarray) -> np.ndarray:
    """Lanczos kernel of radius 3 in float32, with the x -> 0 limit (TensorFlow's kernel)."""
    f32 = np.float32
    pi = f32(3.14159265359)
    x = np.abs(x.astype(f32))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = f32(3) * np.sin(pi * x) * np.sin(pi * x / f32(3)) / (pi * pi * x * x)
    v = np.where(x <= f32(1e-3), f32(1), v)
    return np.where(x > f32(3), f32(0), v).astype(f32)


@functools.lru_cache(maxsize=8)
def _lanczos_spans(n_in: int, n_out: int):
    """Per output index: first input index and (n_out, span) float32 weights, antialiased
    (kernel widened by n_in / n_out when downsampling), half-pixel centres, weights normalised
    to sum 1 — the sampling ``tf.image.resize(method="lanczos3", antialias=True)`` uses."""
    f32 = np.float32
    scale = f32(n_out) / f32(n_in)
    inv_scale = f32(1.0 / float(scale))
    kscale = max(inv_scale, f32(1))
    span = min(2 * int(np.ceil(f32(3) * kscale)) + 1, n_in)
    starts = np.zeros(n_out, dtype=np.int64)
    weights = np.zeros((n_out, span), dtype=f32)
    for x in range(n_out):
        sample = (f32(x) + f32(0.5)) * inv_scale
        lo = int(np.ceil(sample - f32(3) * kscale - f32(0.5)))
        hi = int(np.floor(sample + f32(3) * kscale - f32(0.5)))
        lo, hi = min(max(lo, 0), n_in - 1), min(max(hi, 0), n_in - 1) + 1
        src = np.arange(lo, hi, dtype=f32)
        w = _lanczos3((src + f32(0.5) - sample) * (f32(1) / kscale))
        total = f32(0)
        for v in w:                      # sequential float32 sum
            total = f32(total + v)
        starts[x] = lo
        weights[x, :hi - lo] = w * (f32(1) / total)
    return starts, weights


@functools.lru_cache(maxsize=8)
def _lanczos_matrix(n_in: int, n_out: int) -> np.ndarray:
    """The spans of :func:`_lanczos_spans` as a dense (n_out, n_in) float32 matrix."""
    starts, weights = _lanczos_spans(n_in, n_out)
    m = np.zeros((n_out, n_in), dtype=np.float32)
    for i in range(n_out):
        k = min(weights.shape[1], n_in - int(starts[i]))
        m[i, starts[i]:starts[i] + k] = weights[i, :k]
    m.setflags(write=False)
    return m


def lanczos_resize(img: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Lanczos-3 antialiased resize to ``size`` × ``size`` with the arithmetic of upstream's
    ``tf.image.resize(img, size, method="lanczos3", antialias=True)`` followed by
    ``round``/``clip``/``uint8``: separable, rows then columns, float32 throughout (no
    rounding between the passes), round half to even at the end. The taps are applied as a
    dense float32 matrix product (TensorFlow sums tap by tap: float32 rounding may differ)."""
    img = _check_rgb(img, "image")
    H, W = img.shape[:2]
    if (H, W) == (size, size):
        return np.array(img)
    x = img.astype(np.float32)
    rows = np.tensordot(_lanczos_matrix(H, size), x, axes=(1, 0))          # (size, W, 3)
    out = np.tensordot(rows, _lanczos_matrix(W, size), axes=(1, 1))       # (size, 3, size)
    return np.clip(np.rint(out.transpose(0, 2, 1)), 0, 255).astype(np.uint8)


def upstream_image(raw: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Raw agentview → the canonical 224 uint8 image: rotation, JPEG round trip, lanczos."""
    return lanczos_resize(jpeg_round_trip(rotate180(raw)), size)


def center_crop_resize(img: np.ndarray, crop_scale: float = CROP_SCALE, out_size: int = IMAGE_SIZE) -> np.ndarray:
    """Centre crop of area ``crop_scale`` resized to ``out_size``: ``tf.image.crop_and_resize``
    (bilinear) as upstream's ``crop_and_resize`` calls it, in float32, including TensorFlow's
    uint8 → float (× 1/255) and float → uint8 (clip, × 255.5, truncate) conversions."""
    img = _check_rgb(img, "image")
    H, W = img.shape[:2]
    f32 = np.float32
    x = img.astype(f32) * f32(1.0 / 255.0)
    side = np.clip(np.sqrt(f32(crop_scale)), f32(0), f32(1))
    off = (f32(1) - side) / f32(2)
    lo, hi = off, off + side
    i = np.arange(out_size, dtype=f32)

    def axis(n):
        if out_size > 1:
            scale = (hi - lo) * f32(n - 1) / f32(out_size - 1)
            pos = lo * f32(n - 1) + i * scale
        else:
            pos = np.full(1, f32(0.5) * (lo + hi) * f32(n - 1), dtype=f32)
        pos = pos.astype(f32)
        a = np.floor(pos).astype(np.int64)
        b = np.ceil(pos).astype(np.int64)
        return a, b, (pos - a.astype(f32)).astype(f32)

    ya, yb, yl = axis(H)
    xa, xb, xl = axis(W)
    if ya.min() < 0 or yb.max() > H - 1 or xa.min() < 0 or xb.max() > W - 1:
        raise ValueError("openvla: crop box outside the image")  # cannot happen for crop_scale <= 1
    xl = xl[None, :, None]
    yl = yl[:, None, None]
    top = x[ya][:, xa] + (x[ya][:, xb] - x[ya][:, xa]) * xl
    bot = x[yb][:, xa] + (x[yb][:, xb] - x[yb][:, xa]) * xl
    v = top + (bot - top) * yl
    v = np.clip(v, f32(0), f32(1)) * f32(255.5)
    return np.clip(v, 0, 255).astype(np.uint8)  # float → uint8 cast truncates, as TF's saturate_cast


def prompt_for(instruction: str) -> str:
    """OpenVLA's LIBERO prompt (OpenVLA v1, not v0.1's system prompt)."""
    return PROMPT.format(instruction.lower())


def model_crop(image: np.ndarray) -> np.ndarray:
    """Canonical (224, 224, 3) uint8 → the image the model sees: centre crop 0.9 resized to 224."""
    image = _check_rgb(image, "image")
    if image.shape[:2] != (IMAGE_SIZE, IMAGE_SIZE):
        raise ValueError(f"openvla: image must be ({IMAGE_SIZE}, {IMAGE_SIZE}, 3), got {image.shape}")
    return center_crop_resize(image, CROP_SCALE, IMAGE_SIZE)


def encode_row(processor, empty_token_id: int, image: np.ndarray, instruction: str) -> dict:
    """One step's model inputs on the CPU, as numpy: the centre crop of the canonical (224, 224,
    3) image (``crop``), then ``processor(prompt, crop)`` with the "▁" token appended to
    ``input_ids`` (1, T) int64 (and ``attention_mask``) when the prompt does not end in it, as
    ``predict_action`` does; ``pixel_values`` (1, C, 224, 224) float32 as the processor gives
    them (cast to the model dtype on the device)."""
    from PIL import Image

    crop = model_crop(image)
    enc = processor(prompt_for(instruction), Image.fromarray(crop).convert("RGB"))
    ids = np.asarray(enc["input_ids"], dtype=np.int64)
    mask = enc.get("attention_mask")
    mask = None if mask is None else np.asarray(mask, dtype=np.int64)
    if not bool((ids[:, -1] == empty_token_id).all()):
        ids = np.concatenate([ids, np.full((ids.shape[0], 1), empty_token_id, dtype=np.int64)], axis=1)
        if mask is not None:
            mask = np.concatenate([mask, np.ones_like(mask[:, :1])], axis=1)
    return {"input_ids": ids, "attention_mask": mask, "crop": crop,
            "pixel_values": np.asarray(enc["pixel_values"], dtype=np.float32)}


class RowEncoder:
    """Picklable :func:`encode_row` for env worker processes (``Frontend.encode_fn``): holds the
    processor, or the checkpoint directory to load it from again in the worker (remote-code
    classes are not pickled); returns the row without its ``crop``."""

    def __init__(self, empty_token_id: int, checkpoint_dir: Optional[str] = None, processor=None):
        if processor is None and checkpoint_dir is None:
            raise ValueError("openvla: RowEncoder needs a processor or a checkpoint directory")
        self.empty_token_id = int(empty_token_id)
        self.checkpoint_dir = checkpoint_dir
        self.processor = processor

    def __getstate__(self):
        st = dict(self.__dict__)
        if self.checkpoint_dir is not None:
            st["processor"] = None
        return st

    def __call__(self, image: np.ndarray, instruction: str, state=None) -> dict:
        if self.processor is None:
            from transformers import AutoProcessor

            self.processor = AutoProcessor.from_pretrained(self.checkpoint_dir, trust_remote_code=True,
                                                           local_files_only=True)
        enc = encode_row(self.processor, self.empty_token_id, image, instruction)
        enc.pop("crop")
        return enc


# ---------------------------------------------------------------------------------------
# actions
# ---------------------------------------------------------------------------------------
def tokens_to_normalized(ids, vocab_end: int, n_action_bins: int = 256) -> np.ndarray:
    """Action token ids → normalised actions in [-1, 1]: bin ``vocab_end - id - 1`` clipped to
    the ``n_action_bins - 1`` centres of ``linspace(-1, 1, n_action_bins)``."""
    bins = np.linspace(-1.0, 1.0, int(n_action_bins))
    centers = (bins[:-1] + bins[1:]) / 2.0
    idx = np.clip(int(vocab_end) - np.asarray(ids, dtype=np.int64) - 1, 0, centers.shape[0] - 1)
    return centers[idx]


def unnormalize(normalized: np.ndarray, stats: dict) -> np.ndarray:
    """Masked q01/q99 un-normalisation (``stats`` = ``norm_stats[key]["action"]``); dims whose
    mask is False (the gripper) pass through unchanged."""
    q01 = np.asarray(stats["q01"], dtype=np.float64)
    q99 = np.asarray(stats["q99"], dtype=np.float64)
    mask = np.asarray(stats.get("mask", np.ones_like(q01, dtype=bool)), dtype=bool)
    x = np.asarray(normalized, dtype=np.float64)
    return np.where(mask, 0.5 * (x + 1.0) * (q99 - q01) + q01, x)


def postprocess_gripper(action: np.ndarray) -> np.ndarray:
    """Upstream LIBERO: gripper [0, 1] → [-1, 1], ``np.sign``, then × -1 (-1 opens in LIBERO)."""
    a = np.array(action, dtype=np.float64)
    a[..., -1] = np.sign(2.0 * a[..., -1] - 1.0) * -1.0
    return a


def resolve_unnorm_key(norm_stats: Optional[dict], key: str) -> str:
    """``key`` if present, else ``key + "_no_noops"`` if present (upstream's fallback), else a
    one-line :class:`OpenVLAError` listing the keys."""
    keys = sorted(norm_stats or {})
    if key in keys:
        return key
    if f"{key}_no_noops" in keys:
        return f"{key}_no_noops"
    raise OpenVLAError(f"policy.openvla.unnorm_key = {key!r} is not in the checkpoint's norm_stats "
                       f"(allowed values: {', '.join(keys) if keys else 'none: the checkpoint has no norm_stats'})")


@contextlib.contextmanager
def _without_eos(model):
    """transformers 4.40.1's greedy search falls back to the model's
    ``generation_config.eos_token_id`` when none is passed: clear it for the call, so all 7
    action tokens are always produced."""
    gc = getattr(model, "generation_config", None)
    eos = getattr(gc, "eos_token_id", None)
    try:
        if gc is not None:
            gc.eos_token_id = None
        yield
    finally:
        if gc is not None:
            gc.eos_token_id = eos


def checkpoint_digest(path: Path) -> str:
    """sha256 over the non-hidden files of a checkpoint directory (relative path, size and
    content of each, in sorted order)."""
    h = hashlib.sha256()
    root = Path(path)
    files = sorted(p for p in root.rglob("*") if p.is_file()
                   and not any(part.startswith(".") for part in p.relative_to(root).parts))
    for p in files:
        rel = p.relative_to(root).as_posix()
        fh = hashlib.sha256()
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 23), b""):
                fh.update(chunk)
        h.update(f"{rel}\0{p.stat().st_size}\0{fh.hexdigest()}\n".encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------
# the policy
# ---------------------------------------------------------------------------------------
class OpenVLA(Policy):
    """OpenVLA behind the :class:`~earlywarn.policies.base.Policy` interface.

    Build it with :meth:`load` (or ``make_policy(cfg)`` with ``policy.backend: openvla``).
    ``last_model_image`` holds the 224 crop the model saw at the last :meth:`act`,
    ``last_tokens`` the (B, 7) greedy tokens of the last :meth:`act_envs`.
    """

    policy_id = "openvla"
    image_size = IMAGE_SIZE

    def __init__(self, vla, processor, norm_stats: dict, unnorm_key: str = "libero_10",
                 checkpoint_dir: Optional[str] = None, decode: str = "eager", device: str = "cpu",
                 dtype: str = "float32", camera_size: Optional[int] = CAMERA_SIZE):
        import torch

        if decode not in DECODES:
            raise OpenVLAError(f"policy.openvla.decode = {decode!r} is not allowed (allowed values: {', '.join(DECODES)})")
        self.vla = vla.eval()
        self.processor = processor
        self.norm_stats = norm_stats
        self.unnorm_key = resolve_unnorm_key(norm_stats, unnorm_key)
        self.stats = norm_stats[self.unnorm_key]["action"]
        n = len(self.stats["q01"])
        if n != N_ACTION:
            raise OpenVLAError(f"policy.openvla.unnorm_key = {self.unnorm_key!r}: its action has {n} dims, "
                               f"the LIBERO backend needs {N_ACTION}")
        cfg = vla.config
        self.vocab_end = int(cfg.text_config.vocab_size) - int(cfg.pad_to_multiple_of)
        self.n_action_bins = int(getattr(cfg, "n_action_bins", 256))
        tok = processor.tokenizer
        self.empty_token_id = tok.convert_tokens_to_ids(EMPTY_TOKEN)
        if self.empty_token_id is None or self.empty_token_id == tok.unk_token_id:
            raise OpenVLAError(f"policy.openvla.checkpoint_dir: the tokenizer has no {EMPTY_TOKEN!r} token "
                               f"(OpenVLA's Llama tokenizer has it as id 29871)")
        self.checkpoint_dir = checkpoint_dir
        self.decode = decode
        self.device = torch.device(device)
        self.dtype = getattr(torch, dtype)
        self.camera_size = camera_size
        self._sha256: Optional[str] = None
        self._fast = None
        self._fast_batch = None      # FastActionDecoder of act_envs (batch_size rows)
        self._pinned: dict = {}      # page-locked staging buffers of act_encoded's pixels, by shape
        self._warned_size = False
        self.last_model_image: Optional[np.ndarray] = None
        self.last_tokens: Optional[np.ndarray] = None      # (B, 7) greedy tokens of the last act_envs

    # -- construction ------------------------------------------------------------------
    @classmethod
    def load(cls, checkpoint_dir, unnorm_key: str = "libero_10", device: str = "cuda",
             dtype: str = "bfloat16", decode: str = "eager", attn_implementation: str = "sdpa",
             camera_size: Optional[int] = CAMERA_SIZE) -> "OpenVLA":
        """Load a local Hugging Face checkpoint directory (config.json + remote code + weights)
        with ``AutoModelForVision2Seq`` / ``AutoProcessor`` and ``trust_remote_code``; nothing is
        fetched (``local_files_only``). ``dataset_statistics.json`` in the directory, if present,
        replaces the config's ``norm_stats`` (as upstream's ``get_vla``)."""
        import torch
        import transformers

        check_transformers_version(transformers.__version__)
        if dtype not in DTYPES:
            raise OpenVLAError(f"policy.openvla.dtype = {dtype!r} is not allowed (allowed values: {', '.join(DTYPES)})")
        if decode not in DECODES:
            raise OpenVLAError(f"policy.openvla.decode = {decode!r} is not allowed (allowed values: {', '.join(DECODES)})")
        if attn_implementation not in ATTN_IMPLEMENTATIONS:
            raise OpenVLAError(f"policy.openvla.attn_implementation = {attn_implementation!r} is not allowed "
                               f"(allowed values: {', '.join(ATTN_IMPLEMENTATIONS)})")
        if decode == "fast" and attn_implementation != "sdpa":
            raise OpenVLAError(f"policy.openvla.decode = 'fast' needs policy.openvla.attn_implementation = 'sdpa' "
                               f"(got {attn_implementation!r})")
        if checkpoint_dir is None or not Path(checkpoint_dir).is_dir():
            raise OpenVLAError(f"policy.openvla.checkpoint_dir = {None if checkpoint_dir is None else str(checkpoint_dir)!r} "
                               f"is not an existing directory (set it to a local copy of "
                               f"openvla/openvla-7b-finetuned-libero-10)")
        ckpt = Path(checkpoint_dir).resolve()
        if not (ckpt / "config.json").is_file():
            raise OpenVLAError(f"policy.openvla.checkpoint_dir = {str(ckpt)!r} has no config.json (expected a "
                               f"Hugging Face checkpoint directory of openvla/openvla-7b-finetuned-libero-10)")
        dev = str(device)
        if dev.startswith("cuda") and not torch.cuda.is_available():
            raise OpenVLAError(f"policy.openvla.device = {dev!r} but torch sees no CUDA device (allowed here: cpu)")
        try:
            torch.device(dev)
        except (RuntimeError, TypeError):
            raise OpenVLAError(f"policy.openvla.device = {dev!r} is not a torch device (allowed: cpu, cuda, cuda:N)") from None

        from transformers import AutoModelForVision2Seq, AutoProcessor
        from transformers.utils import is_accelerate_available

        low_mem = is_accelerate_available()
        if not low_mem:
            log.warning("openvla: accelerate is not installed, loading with low_cpu_mem_usage=False "
                        "(install the project's [openvla] extra)")
        vla = AutoModelForVision2Seq.from_pretrained(
            str(ckpt), torch_dtype=getattr(torch, dtype), trust_remote_code=True, low_cpu_mem_usage=low_mem,
            attn_implementation=attn_implementation, local_files_only=True)
        processor = AutoProcessor.from_pretrained(str(ckpt), trust_remote_code=True, local_files_only=True)
        vla = vla.to(dev)
        norm_stats = getattr(vla, "norm_stats", None) or getattr(vla.config, "norm_stats", None)
        stats_file = ckpt / "dataset_statistics.json"
        if stats_file.is_file():
            norm_stats = json.loads(stats_file.read_text())
            vla.norm_stats = norm_stats
        return cls(vla, processor, norm_stats or {}, unnorm_key=unnorm_key, checkpoint_dir=str(ckpt),
                   decode=decode, device=dev, dtype=dtype, camera_size=camera_size)

    # -- Policy interface --------------------------------------------------------------
    def prepare(self, raw: np.ndarray) -> np.ndarray:
        """Raw agentview (H, W, 3) uint8 → canonical (224, 224, 3) uint8: 180° rotation, JPEG
        round trip, lanczos resize. The shift is applied to this image; :meth:`act` crops it."""
        raw = _check_rgb(raw, "raw image")
        if self.camera_size and raw.shape[:2] != (self.camera_size, self.camera_size) and not self._warned_size:
            log.warning(f"openvla: raw image is {raw.shape[0]}x{raw.shape[1]}, upstream renders "
                        f"{self.camera_size}x{self.camera_size} (env.camera_size)")
            self._warned_size = True
        return upstream_image(raw, IMAGE_SIZE)

    def model_image(self, image: np.ndarray) -> np.ndarray:
        """The (224, 224, 3) uint8 image the model sees: centre crop 0.9 resized to 224."""
        return model_crop(image)

    def inputs(self, image: np.ndarray, instruction: str) -> dict:
        """Processor inputs on the model's device: ``input_ids`` ending in the "▁" token (as
        ``predict_action`` appends it), ``attention_mask``, ``pixel_values`` in the model dtype
        (:func:`encode_row`, then moved)."""
        enc = encode_row(self.processor, self.empty_token_id, image, instruction)
        self.last_model_image = enc.pop("crop")
        return self._on_device(enc)

    def _on_device(self, enc: dict) -> dict:
        import torch

        mask = enc.get("attention_mask")
        return {"input_ids": torch.from_numpy(enc["input_ids"]).to(self.device),
                "attention_mask": None if mask is None else torch.from_numpy(mask).to(self.device),
                "pixel_values": torch.from_numpy(enc["pixel_values"]).to(self.device, dtype=self.dtype)}

    def act_tokens(self, image: np.ndarray, instruction: str) -> np.ndarray:
        """(224, 224, 3) uint8 canonical image → (7,) int64 greedy action token ids."""
        import torch

        from earlywarn.policies.openvla.fastdecode import reproducible_attention

        x = self.inputs(image, instruction)
        with torch.no_grad(), reproducible_attention():  # no cuDNN attention: not bit-reproducible
            if self.decode == "fast":
                toks = self._fast_generate(x)
            else:
                n_in = x["input_ids"].shape[1]
                with _without_eos(self.vla):
                    out = self.vla.generate(input_ids=x["input_ids"], attention_mask=x["attention_mask"],
                                            pixel_values=x["pixel_values"], max_new_tokens=N_ACTION,
                                            do_sample=False, eos_token_id=None)
                if out.shape[1] != n_in + N_ACTION:
                    raise RuntimeError(f"openvla: generate returned {out.shape[1] - n_in} new tokens, expected {N_ACTION}")
                toks = out[:, n_in:]
        return toks[0].to("cpu").numpy().astype(np.int64)

    def _fast_generate(self, x: dict):
        from earlywarn.policies.openvla.fastdecode import FastActionDecoder, prismatic_prefix_embeds

        embeds = prismatic_prefix_embeds(self.vla, x["input_ids"], x["pixel_values"])
        L = int(embeds.shape[1])
        if self._fast is None or L > self._fast.max_prefix_len:
            self._fast = FastActionDecoder(self.vla.language_model, n_action_tokens=N_ACTION,
                                           max_prefix_len=L + 64)
        return self._fast.generate(embeds)

    # -- several environments at once --------------------------------------------------------
    def act_tokens_envs(self, images, instructions, capture=None):
        """B rows (own canonical image and instruction each) → ``((B, 7) int64 tokens, acts)``.

        Each row's crop and processor call are its own (as :meth:`inputs`); the vision backbone
        and projector run ONCE on the B images; each row's prefix is then built as
        :func:`~earlywarn.policies.openvla.fastdecode.prismatic_prefix_embeds` builds it, and the
        rows are decoded together under :func:`reproducible_attention`:

        * ``decode: eager``: one ``language_model.generate`` over the rows, left-padded with an
          attention mask when their prompt lengths differ (position ids from the mask, as
          transformers' generation computes them);
        * ``decode: fast``: rows grouped by prefix length, each group one batched
          :class:`~earlywarn.policies.openvla.fastdecode.FastActionDecoder` call (no padding;
          a shard's environments share one task, hence one group).

        ``acts`` (with ``capture``): (B, n_layers, d) float16, row ``i`` from batch row ``i``
        of the final pass (one token per row), else None."""
        return self.act_tokens_encoded([self.inputs(im, ins) for im, ins in zip(images, instructions)], capture)

    def act_tokens_encoded(self, rows, capture=None):
        """:meth:`act_tokens_envs` from rows already encoded: each row :func:`encode_row`'s
        dict (numpy; what a vector rollout's env workers send) or :meth:`inputs`' (on the
        device). Per batch, not per row: the pixels go to the device in one copy (numpy rows:
        through a reused page-locked buffer on CUDA), the vision backbone and projector run
        once, and each group of rows of one prompt length gets its token embeddings and
        prefixes in one call (the same gather and concatenation as
        :func:`~earlywarn.policies.openvla.fastdecode.prismatic_prefix_embeds` per row)."""
        import torch

        from earlywarn.policies.batching import left_pad, length_groups
        from earlywarn.policies.openvla.fastdecode import reproducible_attention

        with torch.no_grad(), reproducible_attention():
            pixels, ids = self._batch_inputs(rows)
            patches = self.vla.projector(self.vla.vision_backbone(pixels))
            embed = self.vla.get_input_embeddings()
            groups = []                      # (row indices, (b, L, H) prefixes), one per prompt length
            for _, idx in length_groups([int(t.shape[1]) for t in ids]):
                g = ids[idx[0]] if len(idx) == 1 else torch.cat([ids[i] for i in idx])
                emb = embed(g)
                groups.append((idx, torch.cat([emb[:, :1, :], patches[idx], emb[:, 1:, :]], dim=1)))
            if self.decode == "fast":
                return self._fast_generate_rows(groups, len(rows), capture)
            prefix = [None] * len(rows)
            for idx, x in groups:
                for j, i in enumerate(idx):
                    prefix[i] = x[j:j + 1]
            x, mask = left_pad(prefix)
            if mask is None:
                mask = torch.ones(x.shape[:2], dtype=torch.long, device=x.device)
            lm = self.vla.language_model
            if capture is not None:
                capture.reset()
            with _without_eos(lm):
                out = lm.generate(inputs_embeds=x, attention_mask=mask, max_new_tokens=N_ACTION,
                                  do_sample=False, eos_token_id=None,
                                  pad_token_id=int(getattr(self.vla.config, "pad_token_id", None) or 0))
            if out.shape[1] < N_ACTION:
                raise RuntimeError(f"openvla: generate returned {out.shape[1]} new tokens, expected {N_ACTION}")
            toks = out[:, -N_ACTION:].to("cpu").numpy().astype(np.int64)
            return toks, (capture.collect_rows() if capture is not None else None)

    def _batch_inputs(self, rows):
        """Rows → ``(pixels (B, C, H, W) in the model dtype on the device, [input_ids (1, T_b)
        on the device per row])``; numpy pixels are concatenated on the host and copied once."""
        import torch

        if all(isinstance(r["pixel_values"], torch.Tensor) for r in rows):
            pix = torch.cat([r["pixel_values"] for r in rows]).to(self.device, dtype=self.dtype)
        else:
            arrs = [np.asarray(r["pixel_values"].cpu() if isinstance(r["pixel_values"], torch.Tensor)
                               else r["pixel_values"], dtype=np.float32) for r in rows]
            shape = (sum(a.shape[0] for a in arrs),) + arrs[0].shape[1:]
            if self.device.type == "cuda":
                host = self._pinned.get(shape)
                if host is None:
                    host = self._pinned[shape] = torch.empty(shape, dtype=torch.float32, pin_memory=True)
                torch.cuda.current_stream(self.device).synchronize()   # the last copy out of it is done
                np.concatenate(arrs, out=host.numpy())
                pix = host.to(self.device, non_blocking=True).to(self.dtype)
            else:
                pix = torch.from_numpy(np.concatenate(arrs)).to(self.dtype)
        ids = [r["input_ids"].to(self.device) if isinstance(r["input_ids"], torch.Tensor)
               else torch.from_numpy(np.asarray(r["input_ids"], dtype=np.int64)).to(self.device) for r in rows]
        return pix, ids

    def _fast_generate_rows(self, groups, n_rows: int, capture):
        """Each group of rows of one prefix length one batched fast decode (see
        :meth:`act_tokens_envs`). The decoder keeps the largest batch seen (smaller groups
        fill the rest with copies of their row 0), rebuilt when a call needs more rows or a
        longer prefix."""
        from earlywarn.policies.openvla.fastdecode import FastActionDecoder

        need_b = max(len(idx) for idx, _ in groups)
        need_L = max(int(x.shape[1]) for _, x in groups)
        dec = self._fast_batch
        if dec is None or dec.batch_size < need_b or dec.max_prefix_len < need_L:
            b = max(need_b, dec.batch_size if dec is not None else 1)
            L = max(need_L, dec.max_prefix_len if dec is not None else 0)
            self._fast_batch = dec = None          # free the old cache and graphs first
            dec = self._fast_batch = FastActionDecoder(self.vla.language_model, n_action_tokens=N_ACTION,
                                                       max_prefix_len=L + 64, batch_size=b)
        toks = np.zeros((n_rows, N_ACTION), dtype=np.int64)
        acts = None
        for idx, x in groups:
            if capture is not None:
                capture.reset()
            toks[idx] = dec.generate(x).to("cpu").numpy()
            if capture is not None:
                got = capture.collect_rows(range(len(idx)))
                if acts is None:
                    acts = np.zeros((n_rows,) + got.shape[1:], dtype=np.float16)
                acts[idx] = got
        return toks, acts

    def act_envs(self, images, instructions, states=None, capture=None):
        """B environments in one batched decode (:meth:`act_tokens_envs`); each row's action
        equals :meth:`act` of that row alone (same greedy tokens). ``states`` are not read.
        Contract: :meth:`Policy.act_envs <earlywarn.policies.base.Policy.act_envs>`."""
        from earlywarn.policies.base import check_env_rows

        images, instructions, _ = check_env_rows(images, instructions, states)
        return self.act_encoded([self.inputs(im, ins) for im, ins in zip(images, instructions)], capture)

    def act_encoded(self, rows, capture=None):
        """``act_envs`` of rows encoded by :func:`encode_row` (the frontend's ``encode``, run in
        the env workers): ``(actions (B, 7), acts or None)``; sets ``last_tokens``."""
        toks, acts = self.act_tokens_encoded(rows, capture)
        self.last_tokens = toks
        return self.tokens_to_action(toks), acts

    def frontend(self):
        """Picklable observation half for env worker processes: ``prepare`` =
        :func:`upstream_image` (rotation, JPEG, lanczos to 224), ``encode`` = :func:`encode_row`
        (centre crop + processor + the "▁" token) with this checkpoint's processor (loaded
        again from ``checkpoint_dir`` in the worker, else pickled); image only, no state."""
        from earlywarn.policies.base import Frontend

        enc = RowEncoder(self.empty_token_id, checkpoint_dir=self.checkpoint_dir,
                         processor=None if self.checkpoint_dir else self.processor)
        return Frontend(self.policy_id, IMAGE_SIZE, functools.partial(upstream_image, size=IMAGE_SIZE),
                        encode_fn=enc)

    def tokens_to_action(self, ids) -> np.ndarray:
        """(7,) token ids → env action (7,) float64 (un-normalised, gripper post-processed); (B, 7)
        ids → (B, 7) actions, each row the same arithmetic as its own call."""
        norm = tokens_to_normalized(ids, self.vocab_end, self.n_action_bins)
        return postprocess_gripper(unnormalize(norm, self.stats))

    def act(self, image: np.ndarray, instruction: str, state=None) -> np.ndarray:
        """OpenVLA conditions on the image and the instruction only: ``state`` is not read
        (``state_from_obs`` returns None for this backend)."""
        return self.tokens_to_action(self.act_tokens(image, instruction))

    def decoder_layers(self):
        return self.vla.language_model.model.layers

    @property
    def sha256(self) -> Optional[str]:
        if self._sha256 is None and self.checkpoint_dir:
            self._sha256 = checkpoint_digest(Path(self.checkpoint_dir))
        return self._sha256

    def describe(self) -> dict:
        import transformers

        tc = self.vla.config.text_config
        return {"policy": self.policy_id, "checkpoint": self.checkpoint_dir, "sha256": self.sha256,
                "n_layers": self.n_layers, "d": self.mlp_dim, "hidden": int(tc.hidden_size),
                "vocab_size": int(tc.vocab_size), "unnorm_key": self.unnorm_key, "decode": self.decode,
                "dtype": str(self.dtype).replace("torch.", ""), "device": str(self.device),
                "attn_implementation": getattr(self.vla.config, "_attn_implementation", None),
                "transformers": transformers.__version__, "image_size": IMAGE_SIZE,
                "pipeline": f"rot180 > jpeg q{JPEG_QUALITY} (Pillow) > lanczos3 {IMAGE_SIZE} (tf arithmetic) > [shift] > "
                            f"centre crop {CROP_SCALE} (tf bilinear) > processor",
                "n_params": int(sum(p.numel() for p in self.vla.parameters()))}
