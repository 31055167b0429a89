"""The embedded default policy: a small vision-language-action model with OpenVLA's shape.

Architecture (all from scratch)::

    image (S, S, 3) uint8 ─► CNN encoder ─► (P, C) patch features ─► MLP projector ─► (P, H)
    encoder stage map ─► spatial soft-argmax ─► (2K,) ─► MLP ─► (1, H) keypoint token  [only if config.keypoints]
    robot state (11,) ─► normalise ─► MLP ─► (1, H) proprio token    [only if config.proprio]
    <s> + patch embeddings [+ keypoint token] [+ proprio token] + prompt-token embeddings
    ─► LlamaForCausalLM (``language_model``)
    ─► 7 action tokens, greedy, with the KV cache (7 decoding passes) ─► 256-bin centres
    ─► un-normalised 6 arm dims, gripper binarised to ±1

The decoder is a ``transformers`` ``LlamaForCausalLM`` at ``model.language_model``, so
``model.language_model.model.layers[i].mlp.down_proj`` is the capture site, as in OpenVLA.
Greedy decoding takes the arg-max over the 256 action ids only (OpenVLA takes it over the whole
vocabulary and clips afterwards; restricting makes an untrained model emit actions too).

The proprio token departs from OpenVLA, which conditions on the image alone. Without it the
mini-VLA could not tell "descending", "holding the mug" and "missed" apart from one 128-px
agentview frame (docs/policy.md). It carries the end-effector position (3), its orientation
(6: two rotation-matrix columns) and the two finger joint positions (2) from the env
observation (:data:`PROPRIO_KEYS`), standardised with the demonstrations' mean and std
(:class:`ProprioNorm`). Visual shifts still change only the image.

Action normalisation (OpenVLA's ``q01``/``q99`` scheme): arm dims ``a`` map to
``clip(2 (a - q01) / (q99 - q01) - 1, -1, 1)`` before binning; the gripper dim (already ±1)
is not normalised and is binarised at 0 on the way out.
"""
from __future__ import annotations

import hashlib
import io
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn

from earlywarn.geometry import quat_xyzw_to_mat   # the expert's convention too
from earlywarn.policies.minivla.fused import FusedDecoder, paused_gc
from earlywarn.policies.minivla.tokenizer import N_BINS, ProjectTokenizer, build_tokenizer
from earlywarn.policies.base import Policy

N_ACTION = 7
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")   # observation keys of the proprio token
PROPRIO_DIM = 11


def _quat_xyzw_columns(q: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w), normalised here → the first two columns of its rotation matrix
    (6,): a continuous orientation code (no sign ambiguity, unlike the quaternion itself)."""
    q = np.asarray(q, dtype=np.float64)
    return quat_xyzw_to_mat(q / max(float(np.linalg.norm(q)), 1e-12))[:, :2].T.reshape(6)


def proprio_from_obs(obs: dict) -> np.ndarray:
    """LIBERO observation dict → (11,) float32: end-effector xyz (m), its orientation as the
    first two columns of the rotation matrix (from ``robot0_eef_quat``, x y z w), the two
    finger joints (m)."""
    try:
        pos, quat, fingers = (np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in PROPRIO_KEYS)
    except KeyError as e:
        raise KeyError(f"minivla: the observation has no {e.args[0]!r} (needed for the proprio token)") from None
    return np.concatenate([pos, _quat_xyzw_columns(quat), fingers]).astype(np.float32)


@dataclass
class MiniVLAConfig:
    """Architecture hyper-parameters (stored in the checkpoint)."""
    image_size: int = 128          # S of the canonical input image
    enc_channels: tuple = (32, 64, 96, 128)   # CNN stages, each stride 2 → S / 16 patches per side
    hidden: int = 192              # decoder hidden size
    intermediate: int = 512        # decoder MLP size (= d of the capture site)
    layers: int = 6
    heads: int = 6
    vocab_size: int = 0            # filled from the tokenizer
    max_positions: int = 256
    proprio: bool = False          # one proprio token after the patches (PROPRIO_KEYS)
    keypoints: int = 0             # K > 0: one spatial-softmax keypoint token after the patches
    keypoint_stage: int = 2        # the encoder stage whose output map the keypoints are read from

    @property
    def n_patches(self) -> int:
        side = self.image_size // (2 ** len(self.enc_channels))
        return side * side


class ImageEncoder(nn.Module):
    """(B, 3, S, S) float in [0, 1] → (B, P, C) patch features, P = (S/16)^2.

    With autograd off (the policy's act calls run under ``torch.inference_mode``) the stages run
    functionally on channels-last copies of the convolution weights (:meth:`_inference_ops`):
    the input is already channels-last (a permuted HWC image), and with the weights in the same
    layout oneDNN does not reorder them at every call. The output equals the modules' (the tests
    allow float32 rounding, ``tests/policies/test_fused_decode.py``; on the committed checkpoint
    it is bit-identical here). Training (autograd on) calls the modules."""

    def __init__(self, channels=(32, 64, 96, 128)):
        super().__init__()
        blocks, c_in, self.stage_ends = [], 3, []
        for c in channels:
            blocks += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(8, c), nn.GELU(),
                       nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(8, c), nn.GELU()]
            self.stage_ends.append(len(blocks) - 1)         # index in ``net`` of each stage's last module
            c_in = c
        self.net = nn.Sequential(*blocks)
        self.register_buffer("mean", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)
        self._ops_key = None
        self._ops = None

    def _inference_ops(self) -> list:
        """Per module of ``net`` a function of the feature map alone: convolutions with
        channels-last copies of their weights (rebuilt when a weight's storage or version
        changes), group norms and GELUs functionally (a module of another kind is called)."""
        convs = [m for m in self.net if isinstance(m, nn.Conv2d)]
        key = [(m.weight.data_ptr(), m.weight._version) for m in convs]
        if key != self._ops_key:
            import functools

            import torch.nn.functional as F

            ops = []
            for m in self.net:
                if isinstance(m, nn.Conv2d) and m.padding_mode == "zeros":
                    w = m.weight.detach().contiguous(memory_format=torch.channels_last)
                    b = None if m.bias is None else m.bias.detach()
                    ops.append(functools.partial(_conv, w=w, b=b, stride=m.stride, padding=m.padding,
                                                 dilation=m.dilation, groups=m.groups))
                elif isinstance(m, nn.GroupNorm):
                    ops.append(functools.partial(_group_norm, g=m.num_groups, w=m.weight, b=m.bias, eps=m.eps))
                elif isinstance(m, nn.GELU):
                    ops.append(functools.partial(F.gelu, approximate=m.approximate))
                else:
                    ops.append(m)
            self._ops, self._ops_key = ops, key
        return self._ops

    def _stages(self, h: torch.Tensor, keep_at: int = -1):
        """``net`` over ``h``; also the output of module ``keep_at`` (None if -1)."""
        mods = self._inference_ops() if not torch.is_grad_enabled() else self.net
        keep = None
        for i, m in enumerate(mods):
            h = m(h)
            if i == keep_at:
                keep = h
        return h, keep

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f, _ = self._stages((x - self.mean) / self.std)     # (B, C, s, s)
        return f.flatten(2).transpose(1, 2)                 # (B, s*s, C)

    def forward_with_map(self, x: torch.Tensor, stage: int):
        """:meth:`forward` and the output map (B, C_stage, S / 2^(stage+1), ...) of stage
        ``stage`` (0-based), from one pass."""
        h, keep = self._stages((x - self.mean) / self.std, self.stage_ends[stage])
        return h.flatten(2).transpose(1, 2), keep


def _conv(h, w, b, stride, padding, dilation, groups):
    return torch.conv2d(h, w, b, stride, padding, dilation, groups)


def _group_norm(h, g, w, b, eps):
    return torch.group_norm(h, g, w, b, eps)


class SpatialSoftmax(nn.Module):
    """(B, C, h, w) feature map → (B, 2K) keypoints: a 1×1 conv to K maps, a softmax over each
    map's h·w positions (a learned temperature), and the expected (x, y) in [-1, 1] under it
    (Levine et al. 2016's spatial soft-argmax). The coordinates move with what the map
    responds to at sub-cell precision, which 4 × 4 patch tokens do not locate."""

    def __init__(self, channels: int, k: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, k, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        h, w = f.shape[-2:]
        a = torch.softmax(self.conv(f).flatten(2) / self.log_temperature.exp(), dim=-1)   # (B, K, h*w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=f.device, dtype=a.dtype),
                                torch.linspace(-1, 1, w, device=f.device, dtype=a.dtype), indexing="ij")
        return torch.cat([a @ xs.reshape(-1, 1), a @ ys.reshape(-1, 1)], dim=-1).flatten(1)   # (B, 2K): x0 y0 x1 y1 ...


class MiniVLAModel(nn.Module):
    """Vision backbone + projector + ``language_model`` (LlamaForCausalLM)."""

    def __init__(self, cfg: MiniVLAConfig):
        super().__init__()
        from transformers import LlamaConfig, LlamaForCausalLM

        self.cfg = cfg
        self.vision_backbone = ImageEncoder(cfg.enc_channels)
        c = cfg.enc_channels[-1]
        self.patch_pos = nn.Parameter(torch.zeros(1, cfg.n_patches, c))
        self.projector = nn.Sequential(nn.Linear(c, cfg.hidden), nn.GELU(), nn.Linear(cfg.hidden, cfg.hidden))
        if cfg.proprio:
            self.proprio_projector = nn.Sequential(nn.Linear(PROPRIO_DIM, cfg.hidden), nn.GELU(),
                                                   nn.Linear(cfg.hidden, cfg.hidden))
        lcfg = LlamaConfig(vocab_size=cfg.vocab_size, hidden_size=cfg.hidden,
                           intermediate_size=cfg.intermediate, num_hidden_layers=cfg.layers,
                           num_attention_heads=cfg.heads, num_key_value_heads=cfg.heads,
                           max_position_embeddings=cfg.max_positions, tie_word_embeddings=False,
                           pad_token_id=0, bos_token_id=2, eos_token_id=3, attn_implementation="eager")
        self.language_model = LlamaForCausalLM(lcfg)
        if cfg.keypoints:
            if not 0 <= cfg.keypoint_stage < len(cfg.enc_channels):
                raise ValueError(f"minivla: keypoint_stage {cfg.keypoint_stage} is not a stage of enc_channels "
                                 f"{list(cfg.enc_channels)}")
            self.keypoint_head = SpatialSoftmax(cfg.enc_channels[cfg.keypoint_stage], cfg.keypoints)
            self.keypoint_projector = nn.Sequential(nn.Linear(2 * cfg.keypoints, cfg.hidden), nn.GELU(),
                                                    nn.Linear(cfg.hidden, cfg.hidden))

    # -- embeddings ------------------------------------------------------------------
    def patch_embeddings(self, images: torch.Tensor) -> torch.Tensor:
        """(B, S, S, 3) uint8 → (B, P, H) projected patch embeddings, followed by the keypoint
        token (B, P + 1, H) when ``cfg.keypoints``."""
        x = images.permute(0, 3, 1, 2).float() / 255.0
        if not self.cfg.keypoints:
            return self.projector(self.vision_backbone(x) + self.patch_pos)
        f, m = self.vision_backbone.forward_with_map(x, self.cfg.keypoint_stage)
        kp = self.keypoint_projector(self.keypoint_head(m))[:, None]
        return torch.cat([self.projector(f + self.patch_pos), kp], dim=1)

    def prefix_embeddings(self, images: torch.Tensor, prompt_ids: torch.Tensor,
                          proprio: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``<s>`` + patches [+ proprio token] + prompt words: (B, 1 + P [+ 1] + L - 1, H).
        ``prompt_ids`` (B, L) starts with ``<s>``; ``proprio`` (B, 11) float, already normalised
        (:class:`ProprioNorm`), required iff ``cfg.proprio``."""
        tok = self.language_model.get_input_embeddings()(prompt_ids)     # (B, L, H)
        return self._assemble(tok, self.patch_embeddings(images), self._proprio_token(images.shape[0], proprio))

    def _proprio_token(self, batch: int, proprio: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
        """(B, 1, H) proprio token embeddings, or None for an image-only model."""
        if self.cfg.proprio:
            if proprio is None or tuple(proprio.shape) != (batch, PROPRIO_DIM):
                got = None if proprio is None else tuple(proprio.shape)
                raise ValueError(f"minivla: this model needs proprio of shape ({batch}, {PROPRIO_DIM}), got {got}")
            return self.proprio_projector(proprio.float())[:, None]
        if proprio is not None:
            raise ValueError("minivla: this model has no proprio token (config.proprio is false)")
        return None

    @staticmethod
    def _assemble(tok, patches, proprio_tok) -> torch.Tensor:
        parts = [tok[:, :1], patches] + ([] if proprio_tok is None else [proprio_tok])
        return torch.cat(parts + [tok[:, 1:]], dim=1)

    def prefix_rows(self, images: torch.Tensor, prompts, proprio: Optional[torch.Tensor] = None) -> list:
        """Per-row prefixes of B rows with their own prompts: the image encoder (and the proprio
        MLP) run once on the whole batch, then row ``i`` is :meth:`prefix_embeddings` of
        ``images[i]`` with ``prompts[i]`` ((1, L_i) ids starting with ``<s>``). Returns a list
        of B tensors (1, 1 + P [+ 1] + L_i - 1, H)."""
        if len(prompts) != images.shape[0]:
            raise ValueError(f"minivla: {images.shape[0]} images but {len(prompts)} prompts")
        emb = self.language_model.get_input_embeddings()
        patches = self.patch_embeddings(images)
        pt = self._proprio_token(images.shape[0], proprio)
        return [self._assemble(emb(p), patches[i:i + 1], None if pt is None else pt[i:i + 1])
                for i, p in enumerate(prompts)]

    def forward_train(self, images, prompt_ids, action_ids, proprio=None) -> torch.Tensor:
        """Teacher-forced logits for the 7 action tokens: (B, 7, V).

        ``images`` (B, S, S, 3) uint8, ``prompt_ids`` (B, L) (same L in the batch: one
        instruction length per batch, or the caller pads on the left with attention), ``action_ids``
        (B, 7), ``proprio`` (B, 11) normalised (proprio models only). Position t of the output
        predicts action token t.
        """
        return self._teacher_forced(self.prefix_embeddings(images, prompt_ids, proprio), action_ids)

    def _teacher_forced(self, prefix: torch.Tensor, action_ids: torch.Tensor,
                        mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Logits (B, 7, V) of the action tokens after ``prefix`` (B, L, H); ``mask`` (B, L) 0/1
        for left-padded prefixes (None: no padding)."""
        x = torch.cat([prefix, self.language_model.get_input_embeddings()(action_ids[:, :-1])], dim=1)
        if mask is None:
            out = self.language_model(inputs_embeds=x, use_cache=False)
        else:
            from earlywarn.policies.batching import positions

            mask = torch.cat([mask, mask.new_ones((mask.shape[0], action_ids.shape[1] - 1))], dim=1)
            out = self.language_model(inputs_embeds=x, attention_mask=mask, position_ids=positions(mask),
                                      use_cache=False)
        return out.logits[:, prefix.shape[1] - 1:]

    def forward_train_rows(self, images, prompts, action_ids, proprio=None) -> torch.Tensor:
        """Teacher-forced logits (B, 7, V) for rows with their own prompts (mixed instructions).

        ``prompts``: B tensors (1, L_i) of ids starting with ``<s>``. The rows' prefixes are
        left-padded to one length (:func:`earlywarn.policies.batching.left_pad`); padding is
        masked and each row's position ids count its real positions only, so row ``i`` gets the
        logits :meth:`forward_train` gives it alone (up to float summation order)."""
        from earlywarn.policies.batching import left_pad

        prefix, mask = left_pad(self.prefix_rows(images, prompts, proprio))
        return self._teacher_forced(prefix, action_ids, mask)

    # -- decoding --------------------------------------------------------------------
    @torch.no_grad()
    def generate_actions(self, images, prompt_ids, return_logits: bool = False, proprio=None):
        """Greedy 7-token decode with the KV cache: 7 passes (prefix, then one token each).

        Returns (B, 7) int64 token ids (and (B, 7, V) logits if asked)."""
        return self.decode_prefix(self.prefix_embeddings(images, prompt_ids, proprio), return_logits=return_logits)

    @torch.no_grad()
    def decode_prefix(self, x: torch.Tensor, attention_mask: Optional[torch.Tensor] = None,
                      return_logits: bool = False):
        """The greedy 7-pass KV-cache decode after prefix embeddings ``x`` (B, L, H).

        ``attention_mask`` None: every position is real (one prompt length in the batch).
        Else (B, L) 0/1 for left-padded rows (:func:`earlywarn.policies.batching.left_pad`):
        padding is masked in every pass and each row's position ids count its real positions
        only, so a row decodes as it would alone. Returns (B, 7) int64 ids [, (B, 7, V) logits]."""
        from earlywarn.policies.batching import positions

        lm = self.language_model
        V = self.cfg.vocab_size
        kw = {}
        if attention_mask is not None:
            mask = attention_mask.long()
            kw = {"attention_mask": mask, "position_ids": positions(mask)}
        past, toks, logits = None, [], []
        for _ in range(N_ACTION):
            out = lm(inputs_embeds=x, past_key_values=past, use_cache=True, **kw)
            past = out.past_key_values
            lg = out.logits[:, -1]                          # (B, V)
            nxt = lg[:, V - N_BINS:].argmax(-1) + (V - N_BINS)
            toks.append(nxt)
            logits.append(lg)
            x = lm.get_input_embeddings()(nxt[:, None])
            if kw:
                mask = torch.cat([kw["attention_mask"], kw["attention_mask"].new_ones((x.shape[0], 1))], dim=1)
                kw = {"attention_mask": mask, "position_ids": kw["position_ids"][:, -1:] + 1}
        ids = torch.stack(toks, 1)
        return (ids, torch.stack(logits, 1)) if return_logits else ids

    @torch.no_grad()
    def generate_actions_nocache(self, images, prompt_ids, return_logits: bool = False, proprio=None):
        """Reference greedy loop without the cache (recomputes the whole sequence each step)."""
        lm = self.language_model
        V = self.cfg.vocab_size
        prefix = self.prefix_embeddings(images, prompt_ids, proprio)
        toks, logits = [], []
        for _ in range(N_ACTION):
            x = prefix if not toks else torch.cat(
                [prefix, lm.get_input_embeddings()(torch.stack(toks, 1))], dim=1)
            lg = lm(inputs_embeds=x, use_cache=False).logits[:, -1]
            toks.append(lg[:, V - N_BINS:].argmax(-1) + (V - N_BINS))
            logits.append(lg)
        ids = torch.stack(toks, 1)
        return (ids, torch.stack(logits, 1)) if return_logits else ids


@dataclass
class ActionNorm:
    """OpenVLA-style bounds of the 6 arm dims (the gripper is not normalised)."""
    q01: list = field(default_factory=lambda: [-1.0] * 6)
    q99: list = field(default_factory=lambda: [1.0] * 6)

    @classmethod
    def fit(cls, actions: np.ndarray) -> "ActionNorm":
        """(N, 7) actions → 1st/99th percentiles of the first 6 dims (widened if degenerate)."""
        a = np.asarray(actions, dtype=np.float64)[:, :6]
        lo, hi = np.quantile(a, 0.01, axis=0), np.quantile(a, 0.99, axis=0)
        hi = np.where(hi - lo < 1e-3, lo + 1e-3, hi)
        return cls([float(v) for v in lo], [float(v) for v in hi])

    def normalize(self, actions: np.ndarray) -> np.ndarray:
        """(..., 7) env actions → (..., 7) in [-1, 1] (gripper passed through, clipped)."""
        a = np.array(actions, dtype=np.float64)
        lo, hi = np.asarray(self.q01), np.asarray(self.q99)
        a[..., :6] = 2.0 * (a[..., :6] - lo) / (hi - lo) - 1.0
        return np.clip(a, -1.0, 1.0)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        """(..., 7) in [-1, 1] → env actions; gripper binarised to ±1 (-1 opens)."""
        a = np.array(x, dtype=np.float64)
        lo, hi = np.asarray(self.q01), np.asarray(self.q99)
        a[..., :6] = (a[..., :6] + 1.0) / 2.0 * (hi - lo) + lo
        a[..., 6] = np.where(a[..., 6] >= 0.0, 1.0, -1.0)
        return a


@dataclass
class ProprioNorm:
    """Standardisation of the 11 proprio dims: ``(x - mean) / std``."""
    mean: list = field(default_factory=lambda: [0.0] * PROPRIO_DIM)
    std: list = field(default_factory=lambda: [1.0] * PROPRIO_DIM)

    @classmethod
    def fit(cls, proprio: np.ndarray) -> "ProprioNorm":
        """(N, 11) → mean and std per dim (std floored at 1e-4)."""
        x = np.asarray(proprio, dtype=np.float64).reshape(-1, PROPRIO_DIM)
        return cls([float(v) for v in x.mean(0)], [float(v) for v in np.maximum(x.std(0), 1e-4)])

    def normalize(self, proprio: np.ndarray) -> np.ndarray:
        """(..., 11) → (..., 11) float32."""
        x = np.asarray(proprio, dtype=np.float64)
        return ((x - np.asarray(self.mean)) / np.asarray(self.std)).astype(np.float32)


def prepare_image(raw: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 as LIBERO renders it → (size, size, 3) uint8 upright (rotated 180°,
    then resized with antialiased bilinear interpolation if the side differs). Used by
    :meth:`MiniVLA.prepare` and by the demonstration recorder, so training and rollouts see
    identical pixels."""
    img = np.asarray(raw)[::-1, ::-1]
    S = int(size)
    if img.shape[0] != S or img.shape[1] != S:
        t = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()
        t = torch.nn.functional.interpolate(t, size=(S, S), mode="bilinear", antialias=True,
                                            align_corners=False)
        img = t[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
    return np.ascontiguousarray(img, dtype=np.uint8)


def _state_bytes(model: nn.Module, cfg: MiniVLAConfig, tok: ProjectTokenizer, norm: ActionNorm,
                 extra: Optional[dict] = None, proprio_norm: Optional[ProprioNorm] = None) -> bytes:
    buf = io.BytesIO()
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    ck = {"format": "earlywarn-minivla-1", "config": asdict(cfg), "tokenizer": tok.to_json(),
          "action_norm": asdict(norm), "state_dict": state, "extra": dict(extra or {})}
    if cfg.proprio:
        ck["proprio_norm"] = asdict(proprio_norm or ProprioNorm())
    torch.save(ck, buf)
    return buf.getvalue()


class MiniVLA(Policy):
    """The mini-VLA behind the :class:`~earlywarn.policies.base.Policy` interface.

    Parameters
    ----------
    model : :class:`MiniVLAModel` (eval mode is set here).
    tokenizer : :class:`~earlywarn.policies.minivla.tokenizer.ProjectTokenizer`.
    norm : :class:`ActionNorm`.
    proprio_norm : :class:`ProprioNorm` (used iff ``model.cfg.proprio``).
    checkpoint : path it was loaded from (or None), ``sha256`` its digest.
    decode : ``"fused"`` (default) or ``"transformers"`` (:data:`DECODES`): how the 7 passes run.
        Both give the same action tokens and captured activations up to float32 rounding (the
        tokens equal on every input tested, the float16 captures equal within float16 storage:
        ``tests/policies/test_fused_decode.py``, ``benchmarks/decode_identity.py``); the fused
        one in a fraction of the time.
    """

    policy_id = "minivla"
    #: the decode paths: ``fused`` (default: :class:`~earlywarn.policies.minivla.fused.FusedDecoder`,
    #: folded copies of the layers' weights, a static KV cache, the capture hooks called per pass)
    #: or ``transformers`` (:meth:`MiniVLAModel.decode_prefix`, ``LlamaForCausalLM.forward`` per
    #: pass: the reference)
    DECODES = ("fused", "transformers")

    def __init__(self, model: MiniVLAModel, tokenizer: ProjectTokenizer, norm: ActionNorm,
                 checkpoint: Optional[str] = None, sha256: Optional[str] = None, threads: int = 1,
                 proprio_norm: Optional[ProprioNorm] = None, decode: str = "fused"):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.norm = norm
        self.proprio_norm = proprio_norm or ProprioNorm()
        self.checkpoint = checkpoint
        self.sha256 = sha256
        self.image_size = model.cfg.image_size
        self.threads = threads
        self.decode = decode
        self._prompt_cache: dict = {}
        self._fused = None

    # -- construction ------------------------------------------------------------------
    @classmethod
    def build_untrained(cls, seed: int = 0, cfg: Optional[MiniVLAConfig] = None,
                        tokenizer: Optional[ProjectTokenizer] = None) -> "MiniVLA":
        """A real, randomly initialised model (seeded) — for tests and for training."""
        tokenizer = tokenizer or build_tokenizer()
        cfg = MiniVLAConfig(**{**asdict(cfg or MiniVLAConfig()), "vocab_size": tokenizer.vocab_size})
        cfg.enc_channels = tuple(cfg.enc_channels)
        g = torch.random.fork_rng()
        with g:
            torch.manual_seed(seed)
            model = MiniVLAModel(cfg)
        return cls(model, tokenizer, ActionNorm())

    @classmethod
    def load(cls, path: str | Path, decode: str = "fused") -> "MiniVLA":
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"policy.minivla.checkpoint: {path} does not exist "
                                    f"(build it with: snakemake {path})")
        raw = path.read_bytes()
        ck = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
        if ck.get("format") != "earlywarn-minivla-1":
            raise ValueError(f"policy.minivla.checkpoint: {path} is not a mini-VLA checkpoint")
        cfg = MiniVLAConfig(**ck["config"])
        cfg.enc_channels = tuple(cfg.enc_channels)
        model = MiniVLAModel(cfg)
        model.load_state_dict(ck["state_dict"])
        pn = ProprioNorm(**ck["proprio_norm"]) if "proprio_norm" in ck else None
        return cls(model, ProjectTokenizer.from_json(ck["tokenizer"]), ActionNorm(**ck["action_norm"]),
                   checkpoint=str(path), sha256=hashlib.sha256(raw).hexdigest(), proprio_norm=pn, decode=decode)

    def save(self, path: str | Path, extra: Optional[dict] = None) -> str:
        """Write the checkpoint (state dict + config + tokenizer JSON + action norm); returns sha256."""
        raw = _state_bytes(self.model, self.model.cfg, self.tokenizer, self.norm, extra, self.proprio_norm)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(raw)
        tmp.replace(path)
        self.checkpoint, self.sha256 = str(path), hashlib.sha256(raw).hexdigest()
        return self.sha256

    # -- Policy interface --------------------------------------------------------------
    def prepare(self, raw: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 as LIBERO renders it → (S, S, 3) uint8 upright (rotated 180°)."""
        return prepare_image(raw, self.image_size)

    def prompt_tensor(self, instruction: str) -> torch.Tensor:
        ids = self._prompt_cache.get(instruction)
        if ids is None:
            ids = torch.tensor([self.tokenizer.prompt_ids(instruction)], dtype=torch.long)
            self._prompt_cache[instruction] = ids
        return ids

    @property
    def uses_state(self) -> bool:
        return bool(self.model.cfg.proprio)

    def state_from_obs(self, obs: dict) -> Optional[np.ndarray]:
        """(11,) float32 robot state for the proprio token, or None for an image-only model."""
        return proprio_from_obs(obs) if self.uses_state else None

    def _proprio_tensor(self, state, batch: int) -> Optional[torch.Tensor]:
        if not self.uses_state:
            return None
        if state is None:
            raise ValueError("minivla: this checkpoint has a proprio token: act() needs state= "
                             "(policy.state_from_obs(obs))")
        x = self.proprio_norm.normalize(np.asarray(state, dtype=np.float64).reshape(-1, PROPRIO_DIM))
        if x.shape[0] == 1 and batch > 1:
            x = np.repeat(x, batch, axis=0)
        return torch.from_numpy(x)

    def _decode(self, x: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """(B, 7) action token ids after prefix embeddings ``x`` (``mask``: left padding), by
        :attr:`decode`."""
        if self.decode == "fused":
            if self._fused is None:
                self._fused = FusedDecoder(self.model.language_model, N_BINS)
            return self._fused.decode(x, mask)
        if self.decode == "transformers":
            return self.model.decode_prefix(x, mask)
        raise ValueError(f"minivla: decode = {self.decode!r} is not allowed (allowed values: {', '.join(self.DECODES)})")

    def _threads(self):
        """Context: torch threads = ``self.threads`` inside (set only when they differ: a
        rollout job runs with 1 thread already, and switching costs time)."""
        import contextlib

        prev = torch.get_num_threads()
        if not self.threads or prev == self.threads:
            return contextlib.nullcontext()

        @contextlib.contextmanager
        def switch():
            torch.set_num_threads(self.threads)
            try:
                yield
            finally:
                torch.set_num_threads(prev)
        return switch()

    def act_tokens(self, image: np.ndarray, instruction: str, state: Optional[np.ndarray] = None) -> np.ndarray:
        """(S, S, 3) uint8 [+ (11,) state] → (7,) int64 action token ids."""
        if image.shape != (self.image_size, self.image_size, 3):
            raise ValueError(f"minivla: image must be ({self.image_size}, {self.image_size}, 3), got {image.shape}")
        return self._tokens(np.ascontiguousarray(image)[None], self.prompt_tensor(instruction),
                            self._proprio_tensor(state, 1))[0]

    def _tokens(self, images: np.ndarray, prompt: torch.Tensor, proprio) -> np.ndarray:
        """(B, S, S, 3) uint8, one prompt (1, L) → (B, 7) int64 token ids, one batched decode."""
        with self._threads(), paused_gc(), torch.inference_mode():
            img = torch.from_numpy(images)
            x = self.model.prefix_embeddings(img, prompt.expand(len(images), -1), proprio)
            return self._decode(x).numpy()

    def act(self, image: np.ndarray, instruction: str, state: Optional[np.ndarray] = None) -> np.ndarray:
        ids = self.act_tokens(image, instruction, state)
        return self.norm.unnormalize(self.tokenizer.token_ids_to_action(ids))

    def act_batch(self, images: np.ndarray, instruction: str, state: Optional[np.ndarray] = None) -> np.ndarray:
        """(B, S, S, 3) uint8 [+ (11,) state, shared by the B images] → (B, 7) actions in ONE
        batched 7-pass decode (the extra action-disagreement calls; about half the time of B
        single calls)."""
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(f"minivla: images must be (B, {self.image_size}, {self.image_size}, 3), "
                             f"got {images.shape}")
        ids = self._tokens(np.ascontiguousarray(images), self.prompt_tensor(instruction),
                           self._proprio_tensor(state, len(images)))
        return self.norm.unnormalize(self.tokenizer.token_ids_to_action(ids))

    def act_envs(self, images, instructions, states=None, capture=None):
        """B environments' rows (own image, instruction, state) in ONE batched 7-pass decode:
        the image encoder runs once on the batch, prompts of different length are left-padded
        (:mod:`earlywarn.policies.batching`). See :meth:`Policy.act_envs
        <earlywarn.policies.base.Policy.act_envs>` for the contract; with ``capture``, its
        hooks' last pass (one token per row, no padding) is split per row."""
        from earlywarn.policies.base import check_env_rows
        from earlywarn.policies.batching import left_pad

        images, instructions, states = check_env_rows(images, instructions, states)
        if images.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(f"minivla: images must be (B, {self.image_size}, {self.image_size}, 3), "
                             f"got {images.shape}")
        proprio = None
        if self.uses_state:
            if any(s is None for s in states):
                raise ValueError("minivla: this checkpoint has a proprio token: act_envs() needs a state "
                                 "for every row (policy.state_from_obs(obs))")
            proprio = self._proprio_tensor(np.stack([np.asarray(s, dtype=np.float64).reshape(PROPRIO_DIM)
                                                     for s in states]), len(states))
        with self._threads(), paused_gc():
            img = torch.from_numpy(np.ascontiguousarray(images))
            with torch.inference_mode():
                rows = self.model.prefix_rows(img, [self.prompt_tensor(s) for s in instructions], proprio)
                x, mask = left_pad(rows)
                if capture is not None:
                    capture.reset()
                ids = self._decode(x, mask).numpy()
            acts = capture.collect_rows() if capture is not None else None
        return self.norm.unnormalize(self.tokenizer.token_ids_to_action(ids)), acts

    def frontend(self):
        """Picklable ``prepare`` / ``state_from_obs`` for env worker processes
        (:class:`~earlywarn.policies.base.Frontend`)."""
        import functools

        from earlywarn.policies.base import Frontend

        return Frontend(self.policy_id, self.image_size, functools.partial(prepare_image, size=self.image_size),
                        proprio_from_obs if self.uses_state else None)

    def act_with_samples(self, image: np.ndarray, samples: np.ndarray, instruction: str,
                         state: Optional[np.ndarray] = None):
        """``image`` and the ``samples`` (B, S, S, 3) in ONE batched decode (:meth:`act_batch` of
        the ``1 + B`` stack): row 0 is the executed action, and batch row 0 is what the capture
        hooks keep. Against an unbatched :meth:`act` the action tokens are the same (argmax
        over the action bins; equal on every step tested, ``tests/collect/test_disagreement.py``),
        but CPU matmuls of a different batch size round differently, so the captured
        activations can differ in their last fp16 bits (docs/rollout.md)."""
        image = np.asarray(image)
        out = self.act_batch(np.concatenate([image[None], np.asarray(samples).reshape((-1,) + image.shape)]),
                             instruction, state)
        return out[0], out[1:]

    def decoder_layers(self):
        return self.model.language_model.model.layers

    def describe(self) -> dict:
        c = self.model.cfg
        return {"policy": self.policy_id, "checkpoint": self.checkpoint, "sha256": self.sha256,
                "n_layers": self.n_layers, "d": self.mlp_dim, "hidden": c.hidden,
                "image_size": c.image_size, "n_patches": c.n_patches, "vocab_size": c.vocab_size,
                "proprio": bool(c.proprio), "keypoints": int(c.keypoints), "decode": self.decode,
                "n_params": int(sum(p.numel() for p in self.model.parameters()))}
