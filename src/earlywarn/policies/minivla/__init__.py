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
    from earlywarn.config import repo_path

    return repo_path(cfg["policy"]["minivla"]["checkpoint"])


def check_config(cfg: Mapping) -> None:
    """Every task of ``env.tasks`` is one the checkpoint was trained on, as its provenance
    record beside it (``<name>.prov.json``) says; checked when a rollout builds the policy
    (not at parse time: retraining on other tasks parses the same config). A checkpoint
    without a record (a test's own) is not checked."""
    import json

    from earlywarn.config import ConfigError

    ck = checkpoint_path(cfg)
    prov = ck.with_name(ck.stem + ".prov.json")
    if not prov.exists():
        return
    try:
        trained = json.loads(prov.read_text())["config"]["env"]["tasks"]
    except (ValueError, KeyError, TypeError):
        return
    missing = [t for t in cfg.get("env", {}).get("tasks", []) if t not in trained]
    if missing:
        raise ConfigError(
            f"config: env.tasks lists {missing}, but policy.minivla.checkpoint {ck} was trained on tasks "
            f"{trained} ({prov.name}); drop them or retrain (snakemake results/policy/minivla/policy.pt "
            f"with these env.tasks, then point policy.minivla.checkpoint at it)")


def _build(cfg: Mapping):
    from earlywarn.policies.minivla.policy import MiniVLA

    check_config(cfg)
    return MiniVLA.load(checkpoint_path(cfg))


BACKEND = register_backend(Backend(
    name="minivla",
    build=_build,
    weights=lambda cfg: [str(checkpoint_path(cfg))],
    resources=lambda cfg: {"mem_mb": 3000, "gpu": 0},
    code=("earlywarn.policies.minivla.policy",),
))
