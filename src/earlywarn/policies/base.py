"""One policy interface, several backends (LeRobot-style).

A rollout step is::

    img = policy.prepare(raw_agentview)      # backend's canonical uint8 image (S, S, 3)
    img = shift(img)                         # visual shift changes only the policy's image
    state = policy.state_from_obs(obs)       # robot proprio, or None (OpenVLA: image only)
    action = policy.act(img, instruction, state)   # (7,) float64, ready for env.step

so the shift lands where the study applies it (OpenVLA: on the 224 image before the centre
crop); the robot state is never shifted. Activation capture hooks ``policy.decoder_layers()[i].mlp.down_proj``.
"""
from __future__ import annotations

import abc
from typing import Callable, Dict

import numpy as np

_BACKENDS: Dict[str, Callable[..., "Policy"]] = {}


def register_backend(name: str):
    def deco(factory):
        _BACKENDS[name] = factory
        return factory
    return deco


class Policy(abc.ABC):
    """A frozen vision-language-action policy.

    Attributes
    ----------
    policy_id : str, short id used in shard paths and episode ids (e.g. ``"minivla"``).
    image_size : int, side S of the canonical image ``prepare`` returns.
    """

    policy_id: str = "policy"
    image_size: int = 224

    @abc.abstractmethod
    def prepare(self, raw: np.ndarray) -> np.ndarray:
        """Raw env camera image (H, W, 3) uint8, as LIBERO renders it (upside down)
        → canonical policy image (S, S, 3) uint8, upright."""

    #: whether ``act`` reads the robot state (``state_from_obs``); False: image + instruction only
    uses_state: bool = False

    def state_from_obs(self, obs: dict):
        """The robot state this backend conditions on, from the env observation dict, or None
        (the default: an image-only policy such as OpenVLA)."""
        return None

    @abc.abstractmethod
    def act(self, image: np.ndarray, instruction: str, state=None) -> np.ndarray:
        """Canonical image (S, S, 3) uint8 + instruction [+ ``state_from_obs(obs)``] → env
        action (7,) float64 (6 OSC_POSE deltas in [-1, 1], gripper in {-1, +1}; -1 opens)."""

    def act_batch(self, images: np.ndarray, instruction: str, state=None) -> np.ndarray:
        """(B, S, S, 3) uint8 → (B, 7) actions, all with the same ``state``. Default: one
        ``act`` per image; a backend may batch (used for the extra action-disagreement calls,
        never for the executed action)."""
        return np.stack([np.asarray(self.act(im, instruction, state), dtype=np.float64) for im in images])

    @abc.abstractmethod
    def decoder_layers(self):
        """The ``torch.nn.ModuleList`` of decoder layers whose ``mlp.down_proj`` is hooked
        (path ``language_model.model.layers`` in both backends)."""

    @property
    def n_layers(self) -> int:
        return len(self.decoder_layers())

    @property
    def mlp_dim(self) -> int:
        """d of the captured site: ``down_proj.in_features``."""
        return int(self.decoder_layers()[0].mlp.down_proj.in_features)

    def reset(self) -> None:
        """Called at the start of every episode (stateless policies need nothing)."""

    def describe(self) -> dict:
        """Manifest fields: policy id, checkpoint path and sha256, architecture summary."""
        return {"policy": self.policy_id, "n_layers": self.n_layers, "d": self.mlp_dim}


def make_policy(cfg: dict) -> Policy:
    """Build the backend ``cfg['policy']['backend']`` from a validated config."""
    name = cfg["policy"]["backend"]
    if name not in _BACKENDS:
        # import lazily so a CPU-only user never imports the OpenVLA stack and vice versa
        import importlib
        importlib.import_module(f"earlywarn.policies.{name}")
    if name not in _BACKENDS:
        raise KeyError(f"policy.backend = {name!r} has no registered backend (allowed: {sorted(_BACKENDS)})")
    return _BACKENDS[name](cfg)
