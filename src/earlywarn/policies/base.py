"""One policy interface, several backends (LeRobot-style).

A rollout step is::

    img = policy.prepare(raw_agentview)      # backend's canonical uint8 image (S, S, 3)
    img = shift(img)                         # visual shift changes only the policy's image
    state = policy.state_from_obs(obs)       # robot proprio, or None (OpenVLA: image only)
    action = policy.act(img, instruction, state)   # (7,) float64, ready for env.step

so the shift lands where the study applies it (OpenVLA: on the 224 image before the centre
crop); the robot state is never shifted. Activation capture hooks ``policy.decoder_layers()[i].mlp.down_proj``.

Each backend is one folder ````src/earlywarn/policies/<name>/```` whose ``__init__`` registers a
:class:`Backend` (cheap to import: no torch): how to build the policy, which files its weights
are (inputs of the rollout rule), what a rollout job needs (memory, GPU), which module holds its
code, and the config rules only it knows. The workflow and :func:`make_policy` read only that.
"""
from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field
from typing import Callable, Dict, Mapping, Optional

import numpy as np


@dataclass(frozen=True)
class Backend:
    """A registered policy backend.

    name : ``policy.backend`` value.
    build : cfg → :class:`Policy` (imports the heavy code).
    weights : cfg → files the weights come from (the rollout rule's inputs; [] if none exist).
    resources : cfg → Snakemake resources of one rollout job (``mem_mb``, ``gpu``, ...).
    code : modules whose source determines the policy's actions (rule code inputs, shard
        fingerprints).
    check : cfg → None, raising :class:`~earlywarn.config.ConfigError` on a value this backend
        cannot run with (called at workflow parse time and by :func:`make_policy`).
    """

    name: str
    build: Callable[[Mapping], "Policy"]
    weights: Callable[[Mapping], list]
    resources: Callable[[Mapping], dict]
    code: tuple = ()
    check: Callable[[Mapping], None] = field(default=lambda cfg: None)


BACKENDS: Dict[str, Backend] = {}


def register_backend(backend: Backend) -> Backend:
    """Add ``backend`` to :data:`BACKENDS` (a backend folder's ``__init__`` calls this)."""
    BACKENDS[backend.name] = backend
    return backend


def backend(name: str) -> Backend:
    """The registered backend ``name``, importing ``earlywarn.policies.<name>`` if needed."""
    if name not in BACKENDS:
        try:
            importlib.import_module(f"earlywarn.policies.{name}")
        except ModuleNotFoundError:
            pass
    if name not in BACKENDS:
        raise KeyError(f"policy.backend = {name!r} has no registered backend (allowed: {sorted(BACKENDS)})")
    return BACKENDS[name]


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

    def act_envs(self, images, instructions, states=None, capture=None):
        """One decision for each of B environments: row ``i`` is its own image, instruction and
        state (the vector rollout, :mod:`earlywarn.collect.vector`, calls this once per step
        for all its environments).

        Parameters
        ----------
        images : (B, S, S, 3) uint8 (or a sequence of B such images), canonical images.
        instructions : sequence of B strings (rows may differ; prompts of different length are
            padded inside the backend, never across rows' results).
        states : None, or a sequence of B ``state_from_obs`` values (None entries allowed for
            an image-only backend).
        capture : an entered :class:`~earlywarn.policies.capture.ActivationCapture` on this
            policy's layers, or None.

        Returns
        -------
        (actions, acts) : (B, 7) float64 env actions, each equal to ``act`` of that row alone
            (the same greedy tokens; batching may change float bits of the activations); and,
            with ``capture``, (B, n_layers, d) float16: row ``i`` = what ``capture.collect()``
            gives after ``act`` of row ``i`` alone (the final decoding pass's real positions,
            averaged), else None.

        Default: one :meth:`act` per row (any backend); minivla and openvla batch the rows in
        one decode.
        """
        images, instructions, states = check_env_rows(images, instructions, states)
        acts = None
        actions = []
        for i in range(len(images)):
            if capture is not None:
                capture.reset()
            actions.append(np.asarray(self.act(images[i], instructions[i], states[i]), dtype=np.float64).reshape(7))
            if capture is not None:
                row = capture.collect()
                if acts is None:
                    acts = np.zeros((len(images),) + row.shape, dtype=np.float16)
                acts[i] = row
        return np.stack(actions), acts

    def act_encoded(self, rows, capture=None):
        """:meth:`act_envs` of rows made by this policy's ``frontend().encode_fn`` (only backends
        whose frontend has one)."""
        raise NotImplementedError(f"policy {self.policy_id!r} has no act_encoded() (its frontend encodes nothing)")

    def frontend(self) -> "Frontend":
        """The picklable observation half of this policy (``prepare`` and ``state_from_obs``),
        run by environment worker processes that hold no weights (:mod:`earlywarn.collect.vector`).
        Backends that support ``rollout.envs > 1`` override this."""
        raise NotImplementedError(f"policy {self.policy_id!r} has no frontend(): rollout.envs > 1 "
                                  f"is not supported by this backend (set rollout.envs: 1)")

    def act_with_samples(self, image: np.ndarray, samples: np.ndarray, instruction: str, state=None):
        """The policy's own action on ``image`` and the extra actions on ``samples`` (the action-
        disagreement copies), with the capture hooks left holding the passes of ``image``.

        Returns ``(action (7,), extra (B, 7))``, both float64. Default: ``act_batch(samples)``,
        then ``act(image)`` last, so the action is exactly ``act``'s. A backend may instead run
        all ``1 + B`` images in ONE batched decode with ``image`` at batch row 0 (the row
        :class:`~earlywarn.policies.capture.ActivationCapture` keeps); it then documents what the
        batch changes (the mini-VLA: see ``docs/rollout.md``)."""
        samples = np.asarray(samples)
        extra = (self.act_batch(samples, instruction, state) if len(samples)
                 else np.zeros((0, 7), dtype=np.float64))
        action = np.asarray(self.act(image, instruction, state), dtype=np.float64).reshape(7)
        return action, np.asarray(extra, dtype=np.float64).reshape(-1, 7)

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


@dataclass(frozen=True)
class Frontend:
    """The half of a policy that turns an env observation into the policy's inputs, with no
    weights: picklable, so each environment worker process of a vector rollout builds its
    images and states itself while one policy process decodes them all.

    ``prepare_fn(raw) -> (S, S, 3) uint8`` and ``state_fn(obs) -> state`` (None: image-only)
    must be picklable (module-level functions or ``functools.partial`` of them); they are
    the same functions the policy's own ``prepare`` / ``state_from_obs`` call.
    ``encode_fn(image, instruction, state) -> row`` (optional, picklable) turns the shifted
    image into the policy's model inputs in the worker too (openvla: crop + processor), and the
    policy process decodes such rows with :meth:`Policy.act_encoded`."""

    policy_id: str
    image_size: int
    prepare_fn: Callable
    state_fn: Optional[Callable] = None
    encode_fn: Optional[Callable] = None

    @property
    def uses_state(self) -> bool:
        return self.state_fn is not None

    def prepare(self, raw: np.ndarray) -> np.ndarray:
        return self.prepare_fn(raw)

    def state_from_obs(self, obs: dict):
        return None if self.state_fn is None else self.state_fn(obs)


def check_env_rows(images, instructions, states=None):
    """Validate the rows of :meth:`Policy.act_envs`; returns ``(images, instructions, states)``
    with ``states`` a list of B entries (None filled in). One-line ``ValueError`` on a length
    mismatch."""
    images = np.asarray(images) if not isinstance(images, np.ndarray) else images
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"act_envs: images must be (B, S, S, 3), got {images.shape}")
    B = images.shape[0]
    instructions = [str(x) for x in instructions]
    if len(instructions) != B:
        raise ValueError(f"act_envs: {B} images but {len(instructions)} instructions")
    states = [None] * B if states is None else list(states)
    if len(states) != B:
        raise ValueError(f"act_envs: {B} images but {len(states)} states")
    return images, instructions, states


def make_policy(cfg: Mapping) -> Policy:
    """Build the backend ``cfg['policy']['backend']`` from a validated config (its config rules
    are checked first)."""
    b = backend(cfg["policy"]["backend"])
    b.check(cfg)
    return b.build(cfg)
