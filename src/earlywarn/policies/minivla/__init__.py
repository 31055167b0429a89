"""The embedded mini-VLA backend (``policy.backend: minivla``): an OpenVLA-shaped model the
pipeline trains itself (:mod:`.policy`) with the project tokenizer (:mod:`.tokenizer`).

Importing this package registers the backend without importing torch; the model code is
imported when a policy is built.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from earlywarn.policies.base import Backend, register_backend


def checkpoint_path(cfg: Mapping) -> Path:
    """``policy.minivla.checkpoint`` as given (relative to the working directory), else relative
    to the repository (the committed checkpoint, for ``--directory`` runs)."""
    from earlywarn.config import REPO_ROOT

    p = Path(cfg["policy"]["minivla"]["checkpoint"])
    if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
        p = REPO_ROOT / p
    return p


def _build(cfg: Mapping):
    from earlywarn.policies.minivla.policy import MiniVLA

    return MiniVLA.load(checkpoint_path(cfg))


BACKEND = register_backend(Backend(
    name="minivla",
    build=_build,
    weights=lambda cfg: [str(checkpoint_path(cfg))],
    resources=lambda cfg: {"mem_mb": 3000, "gpu": 0},
    code=("earlywarn.policies.minivla.policy",),
))
