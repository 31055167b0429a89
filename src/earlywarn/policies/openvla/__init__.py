"""The study's own policy (``policy.backend: openvla``): OpenVLA-7B from a local checkpoint
directory on a GPU machine (:mod:`.policy`), with an optional CUDA-graph fast decode
(:mod:`.fastdecode`).

Importing this package registers the backend without importing torch or transformers (the
model code in :mod:`.policy` imports them when a policy is built).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from earlywarn.policies.base import Backend, register_backend
from earlywarn.policies.openvla.policy import CAMERA_SIZE


def check_config(cfg: Mapping) -> None:
    """A local checkpoint directory, and the camera size upstream renders (unless waived)."""
    from earlywarn.config import ConfigError

    o = cfg["policy"]["openvla"]
    ckpt = o.get("checkpoint_dir")
    if not ckpt or not Path(ckpt).is_dir():
        raise ConfigError(f"config: policy.openvla.checkpoint_dir = {ckpt!r} is not an existing directory "
                          f"(set it to a local copy of openvla/openvla-7b-finetuned-libero-10)")
    cam = int(cfg.get("env", {}).get("camera_size", CAMERA_SIZE))
    if o.get("require_camera_size", True) and cam != CAMERA_SIZE:
        raise ConfigError(f"config: env.camera_size = {cam} is not allowed with policy.backend = openvla "
                          f"(allowed values: {CAMERA_SIZE}, as upstream renders agentview; or set "
                          f"policy.openvla.require_camera_size = false)")


def weight_files(cfg: Mapping) -> list:
    """The checkpoint's ``config.json`` (none if the directory does not hold one)."""
    cdir = cfg["policy"]["openvla"]["checkpoint_dir"]
    cj = Path(cdir) / "config.json" if cdir else None
    return [str(cj)] if cj is not None and cj.is_file() else []


def _build(cfg: Mapping):
    from earlywarn.policies.openvla.policy import OpenVLA

    o = cfg["policy"]["openvla"]
    return OpenVLA.load(o.get("checkpoint_dir"), unnorm_key=o.get("unnorm_key", "libero_10"),
                        device=o.get("device", "cuda"), dtype=o.get("dtype", "bfloat16"),
                        decode=o.get("decode", "eager"), attn_implementation=o.get("attn_implementation", "sdpa"),
                        camera_size=int(cfg.get("env", {}).get("camera_size", CAMERA_SIZE)))


BACKEND = register_backend(Backend(
    name="openvla",
    build=_build,
    weights=weight_files,
    resources=lambda cfg: {"mem_mb": 24000, "gpu": 1},
    code=("earlywarn.policies.openvla.policy", "earlywarn.policies.openvla.fastdecode"),
    check=check_config,
))
