"""The model package's public face: the MViTv2 backbone, PViT-6D, and checkpoint I/O.

    from pvit6d.models import build_backbone, create_model, load_checkpoint
    backbone = build_backbone("b")                 # timm's mvitv2_base parameter names
    model = create_model("b", num_objects=8)       # PViT-6D with pose tokens, SCIT and heads
    ckpt = load_checkpoint("runs/x/best")          # weights + config + preprocessing + objects

The submodules (mvitv2, pvit6d, checkpoint, decode, foreign_keys, ...) stay importable for
everything else.
"""

from __future__ import annotations

from pvit6d.models.checkpoint import (
    Checkpoint,
    CheckpointError,
    Preprocessing,
    load_checkpoint,
    save_checkpoint,
)
from pvit6d.models.decode import decode_poses
from pvit6d.models.foreign_keys import LoadReport, load_pretrained
from pvit6d.models.mvitv2 import VARIANTS, MViTv2, MViTv2Config, build_backbone, get_config
from pvit6d.models.pvit6d import PViT6D, PViT6DConfig, PViT6DOutput, create_model

__all__ = [
    "VARIANTS",
    "Checkpoint",
    "CheckpointError",
    "LoadReport",
    "MViTv2",
    "MViTv2Config",
    "PViT6D",
    "PViT6DConfig",
    "PViT6DOutput",
    "Preprocessing",
    "build_backbone",
    "create_model",
    "decode_poses",
    "get_config",
    "load_checkpoint",
    "load_pretrained",
    "save_checkpoint",
]
