"""PViT-6D: an MViTv2 encoder with pose tokens, a scene-complexity token and three heads.

Three prefix tokens are prepended to the patch tokens of the backbone, in this order:
  0. rotation token     = rot_embed[class]     (learned per-class embedding)
  1. translation token  = trans_embed[class]   (learned per-class embedding)
  2. SCIT               = one learned token (scene-complexity identifier), last, so the backbone's
                          SCCA pooling can read it (see pvit6d/models/scca.py).
Heads (3-layer MLPs) read the final tokens:
  rotation token    -> 6D rotation (allocentric by default; first two columns of R_allo)
  translation token -> (gamma_x, gamma_y, gamma_z): SITP offsets and the depth encoding `z_mode`
  SCIT              -> one confidence logit per class; sigmoid(logit) is the pose confidence, and
                       the argmax over classes refines the detector's class.
With `amodal_head`, a fourth head on the translation token predicts how far the object's whole projected
box reaches past its visible box, per side (`PViT6DOutput.amodal`): what the box fit needs to tell an
object that is hidden in part from one that is far away (geometry/box_fit.py).
`forward` returns the raw head outputs; `pvit6d.models.decode.decode_poses` turns them into R, t.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import nn

from pvit6d.geometry.translation import Z_MODES
from pvit6d.models.mvitv2 import VARIANTS, build_backbone

SCCA_VARIANTS = ("none", "conv-q", "attn-q", "conv-qkv", "attn-qkv")
NUM_PREFIX_TOKENS = 3
# Initial head outputs: identity rotation, RoI-centred object at a typical SIZP depth code.
_ROT6D_INIT = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
_GAMMA_Z_INIT = {"sizp": 1.2, "sitp": 1.0, "absolute": 1.0}


@dataclass(frozen=True)
class PViT6DConfig:
    """Everything that defines the network (saved in every checkpoint's sidecar)."""

    variant: str = "s"
    num_objects: int = 1
    scca: str = "attn-q"
    z_mode: str = "sizp"
    allocentric: bool = True
    input_size: int = 224
    head_hidden: int = 256
    drop_path_rate: float = 0.1
    abs_pos: bool = False  # absolute position embedding of the patch tokens (for training from scratch)
    amodal_head: bool = False  # predict the whole (amodal) box from the visible one (PViT6DOutput.amodal)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown backbone variant {self.variant!r}; expected one of {sorted(VARIANTS)}")
        if self.scca not in SCCA_VARIANTS:
            raise ValueError(f"unknown SCCA variant {self.scca!r}; expected one of {SCCA_VARIANTS}")
        if self.z_mode not in Z_MODES:
            raise ValueError(f"unknown depth encoding {self.z_mode!r}; expected one of {Z_MODES}")
        if self.num_objects < 1:
            raise ValueError(f"num_objects must be >= 1, got {self.num_objects}")
        if self.input_size < 32 or self.input_size % 32:
            raise ValueError(f"input_size must be a positive multiple of 32, got {self.input_size}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PViT6DConfig:
        """Build from a sidecar dict; unknown keys are an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown PViT-6D config keys {unknown}; expected a subset of {sorted(known)}")
        return cls(**values)


class PViT6DOutput(NamedTuple):
    """Raw head outputs for a batch of B RoIs."""

    rot6d: torch.Tensor  # (B, 6) first two columns of the (allocentric) rotation, not yet orthonormal
    gamma: torch.Tensor  # (B, 3) gamma_x, gamma_y (SITP) and gamma_z (per config.z_mode)
    conf_logits: torch.Tensor  # (B, num_objects) confidence logits, one per class
    # (B, 4) with the amodal head, else None: per side (left, top, right, bottom) how far the object's whole
    # projected box reaches past its visible box, in units of the visible box's width (left, right) or height
    amodal: torch.Tensor | None = None


def _mlp(dim_in: int, hidden: int, dim_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(dim_in, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, dim_out)
    )


class PViT6D(nn.Module):
    """The PViT-6D network: forward(images (B,3,S,S) normalised, obj_index (B,) int64) -> PViT6DOutput."""

    def __init__(self, config: PViT6DConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = build_backbone(
            config.variant,
            num_prefix_tokens=NUM_PREFIX_TOKENS,
            scca=config.scca,
            img_size=config.input_size,
            drop_path=config.drop_path_rate,
            abs_pos=config.abs_pos,
        )
        dim_in, dim = self.backbone.embed_dim, self.backbone.num_features
        self.rot_embed = nn.Embedding(config.num_objects, dim_in)
        self.trans_embed = nn.Embedding(config.num_objects, dim_in)
        self.scit = nn.Parameter(torch.zeros(1, 1, dim_in))
        self.rot_head = _mlp(dim, config.head_hidden, 6)
        self.trans_head = _mlp(dim, config.head_hidden, 3)
        self.conf_head = _mlp(dim, config.head_hidden, config.num_objects)
        self.amodal_head = _mlp(dim, config.head_hidden, 4) if config.amodal_head else None
        self._init_weights()

    def _init_weights(self) -> None:
        for table in (self.rot_embed, self.trans_embed):
            nn.init.trunc_normal_(table.weight, std=0.02)
        nn.init.trunc_normal_(self.scit, std=0.02)
        heads = [self.rot_head, self.trans_head, self.conf_head] + ([self.amodal_head] if self.amodal_head else [])
        for head in heads:
            for layer in head:
                if isinstance(layer, nn.Linear):
                    nn.init.trunc_normal_(layer.weight, std=0.02)
                    nn.init.zeros_(layer.bias)
        with torch.no_grad():
            self.rot_head[-1].bias.copy_(torch.tensor(_ROT6D_INIT))
            self.trans_head[-1].bias[2] = _GAMMA_Z_INIT[self.config.z_mode]

    def prefix_tokens(self, obj_index: torch.Tensor) -> torch.Tensor:
        """(B,) class indices -> (B, 3, embed_dim): rotation, translation and SCIT tokens."""
        if obj_index.dtype != torch.int64 or obj_index.dim() != 1:
            raise TypeError(
                f"obj_index must be an int64 tensor of shape (B,), got {obj_index.dtype} {tuple(obj_index.shape)}"
            )
        B = obj_index.shape[0]
        rot = self.rot_embed(obj_index)[:, None]
        trans = self.trans_embed(obj_index)[:, None]
        return torch.cat((rot, trans, self.scit.expand(B, -1, -1)), dim=1)

    def forward(self, images: torch.Tensor, obj_index: torch.Tensor) -> PViT6DOutput:
        tokens = self.backbone.forward_features(images, prefix_tokens=self.prefix_tokens(obj_index).to(images.dtype))
        rot_tok, trans_tok, scit_tok = tokens[:, 0], tokens[:, 1], tokens[:, 2]
        amodal = None if self.amodal_head is None else self.amodal_head(trans_tok)
        return PViT6DOutput(self.rot_head(rot_tok), self.trans_head(trans_tok), self.conf_head(scit_tok), amodal)


def create_model(variant: str, num_objects: int, **overrides: Any) -> PViT6D:
    """Build PViT-6D for `num_objects` classes; `overrides` set PViT6DConfig fields (scca, z_mode, ...)."""
    values: dict[str, Any] = {"variant": variant, "num_objects": num_objects, **overrides}
    if "input_size" not in overrides:
        values["input_size"] = VARIANTS[variant].img_size
    return PViT6D(PViT6DConfig.from_dict(values))
