"""MViTv2 image encoder with N prefix tokens (the PViT-6D backbone).

Architecture = the frozen dataclass MViTv2Config plus the named VARIANTS; build_backbone(variant,
num_prefix_tokens, **overrides) builds one. Parameter names equal timm's mvitv2_small / base /
large without the classifier head (``stages.{i}.blocks.{j}...``, ``patch_embed.proj``, ``norm``),
so a timm state dict without ``head.*`` loads with strict=True (for scca="none"). The module holds
no class token: prefix tokens (pose tokens, SCIT, a class token, ...) are passed to
forward_features. They are never pooled and never get relative-position terms; with one prefix
token this is exactly timm's cls-token MViTv2.

Layout: tokens are (B, N + h*w, C), prefix tokens first, patches row-major. Stage i has
embed_dim * 2**i channels and num_heads * 2**i heads; each stage after the first starts with a
block whose query pooling has stride q_stride; keys/values are pooled with the adaptive stride
(kv_stride at stage 0, divided by q_stride at every later stage start, at least 1).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .attention import PoolingAttention
from .cnn_stem import CnnPatchEmbed, get_stem_spec
from .scca import AttnSCCA, ConvSCCA, check_scca_variant


class ConfigError(ValueError):
    """An invalid MViTv2 configuration: unknown field, unknown variant or inconsistent values."""


@dataclass(frozen=True)
class MViTv2Config:
    """Architecture of an MViTv2 encoder. Sizes in pixels (images) and channels (tokens)."""

    depths: tuple[int, ...] = (1, 2, 11, 2)  # blocks per stage
    embed_dim: int = 96  # channels of stage 0; doubled at every later stage
    num_heads: int = 1  # heads of stage 0; doubled at every later stage
    img_size: int = 224  # square input side; the relative-position tables are sized for it
    in_chans: int = 3
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    patch_kernel: int = 7
    patch_stride: int = 4
    patch_padding: int = 3
    pool_kernel: tuple[int, int] = (3, 3)  # depthwise conv kernel of the q/k/v pooling
    q_stride: int = 2  # query-pooling stride of the first block of every stage but the first
    kv_stride: int = 4  # key/value-pooling stride at stage 0 (adaptive: / q_stride per stage)
    residual_pooling: bool = True
    rel_pos: bool = True  # decomposed relative positions
    abs_pos: bool = False  # learned absolute position embedding of the patch tokens (MViTv1 style; timm use_abs_pos)
    expand_attn: bool = True  # True: stage-start attention widens (s, b); False: a stage's last MLP does (l)
    norm_eps: float = 1e-6
    drop_path: float = 0.0  # stochastic-depth rate of the last block (linear from 0)
    scca: str = "none"  # none | conv-q | attn-q | conv-qkv | attn-qkv (see scca.py)
    num_prefix_tokens: int = 0  # N; the SCIT is the last one when scca != "none"
    # "conv": the strided conv patch embedding (MViTv2's); or a pretrained CNN stem of cnn_stem.STEMS, whose
    # output stride must equal patch_stride (the hybrid variants; the patch_kernel/padding fields go unused)
    stem: str = "conv"

    def __post_init__(self) -> None:
        for name in ("depths", "pool_kernel"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        if not self.depths or any(not isinstance(d, int) or d < 1 for d in self.depths):
            raise ConfigError(f"depths must be a non-empty tuple of positive ints, got {self.depths!r}")
        if self.embed_dim % self.num_heads:
            raise ConfigError(f"embed_dim={self.embed_dim} is not divisible by num_heads={self.num_heads}")
        if len(self.pool_kernel) != 2 or any(k < 1 or k % 2 == 0 for k in self.pool_kernel):
            raise ConfigError(f"pool_kernel must be two odd positive ints, got {self.pool_kernel!r}")
        if self.q_stride < 1 or self.kv_stride < 1:
            raise ConfigError(f"strides must be >= 1, got q_stride={self.q_stride}, kv_stride={self.kv_stride}")
        if self.num_prefix_tokens < 0:
            raise ConfigError(f"num_prefix_tokens must be >= 0, got {self.num_prefix_tokens}")
        try:
            check_scca_variant(self.scca)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        if self.scca != "none" and self.num_prefix_tokens < 1:
            raise ConfigError(
                f"scca={self.scca!r} needs the SCIT, the last prefix token: num_prefix_tokens must be "
                f">= 1, got {self.num_prefix_tokens}"
            )
        if self.stem != "conv":
            try:
                spec = get_stem_spec(self.stem)
            except ValueError as err:
                raise ConfigError(str(err)) from None
            if spec.stride != self.patch_stride:
                raise ConfigError(f"stem {self.stem!r} has stride {spec.stride}, but patch_stride={self.patch_stride}")
            if self.in_chans != 3:
                raise ConfigError(f"stem {self.stem!r} takes RGB images, but in_chans={self.in_chans}")
        if self.img_size % self.patch_stride:
            raise ConfigError(f"img_size={self.img_size} is not divisible by patch_stride={self.patch_stride}")
        sizes = self.stage_sizes
        size = self.img_size // self.patch_stride
        for i, (q, kv) in enumerate(self.stage_strides):
            if size % q or (size // q) % kv:
                raise ConfigError(
                    f"img_size={self.img_size}: stage {i} map {size}x{size} does not divide by its "
                    f"q stride {q} and kv stride {kv} (stage sizes would be {sizes})"
                )
            size //= q

    @property
    def num_stages(self) -> int:
        return len(self.depths)

    @property
    def stage_dims(self) -> tuple[int, ...]:
        """Channels of each stage (embed_dim doubling)."""
        return tuple(self.embed_dim * 2**i for i in range(self.num_stages))

    @property
    def stage_heads(self) -> tuple[int, ...]:
        """Attention heads of each stage (num_heads doubling)."""
        return tuple(self.num_heads * 2**i for i in range(self.num_stages))

    @property
    def stage_strides(self) -> tuple[tuple[int, int], ...]:
        """(q stride of the stage's first block, kv stride of all its blocks) per stage."""
        out, kv = [], self.kv_stride
        for i in range(self.num_stages):
            q = self.q_stride if i > 0 else 1
            if q > 1:
                kv = max(kv // q, 1)
            out.append((q, kv))
        return tuple(out)

    @property
    def stage_sizes(self) -> tuple[int, ...]:
        """Side of the patch map inside each stage (after its first block's q pooling)."""
        out, size = [], self.img_size // self.patch_stride
        for q, _ in self.stage_strides:
            size = -(-size // q)
            out.append(size)
        return tuple(out)

    @property
    def num_features(self) -> int:
        """Channels of the output tokens."""
        return self.stage_dims[-1]

    def replace(self, **overrides: Any) -> MViTv2Config:
        """A copy with some fields replaced; an unknown field raises ConfigError."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigError(f"unknown MViTv2Config field(s) {unknown}; known fields: {sorted(known)}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of all fields (tuples become lists in JSON)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MViTv2Config:
        """Inverse of to_dict; unknown keys raise ConfigError."""
        return cls().replace(**data)


# name -> architecture. s / b / l: the MViTv2 paper's (and timm's mvitv2_small / _base / _large)
# ImageNet models at 224 px; t: MViTv2-T. The CPU variants train on a 2-core CPU.
VARIANTS: dict[str, MViTv2Config] = {
    "s": MViTv2Config(depths=(1, 2, 11, 2)),
    "b": MViTv2Config(depths=(2, 3, 16, 3)),
    "l": MViTv2Config(depths=(2, 6, 36, 4), embed_dim=144, num_heads=2, expand_attn=False),
    "t": MViTv2Config(depths=(1, 2, 5, 2)),
    # CPU variants: see bench/model.py --train for their training throughput on this machine.
    "xs": MViTv2Config(depths=(1, 1, 3, 1), embed_dim=48, img_size=128),
    "xxs": MViTv2Config(depths=(1, 1, 2, 1), embed_dim=32, img_size=128),
    # Hybrid: ImageNet-pretrained EfficientNet-Lite0 stages (stride 16) as the patch embedding, then two
    # pooling-attention stages (8x8 then 4x4 patches at 128 px) carrying the prefix tokens and SCCA.
    "lite0": MViTv2Config(depths=(3, 1), embed_dim=128, num_heads=2, img_size=128, stem="efficientnet_lite0",
                          patch_stride=16, kv_stride=1),
}


def get_config(variant: str, **overrides: Any) -> MViTv2Config:
    """VARIANTS[variant] with overrides applied; unknown variant or field raises ConfigError."""
    if variant not in VARIANTS:
        raise ConfigError(f"unknown MViTv2 variant {variant!r}; known: {sorted(VARIANTS)}")
    return VARIANTS[variant].replace(**overrides)


class DropPath(nn.Module):
    """Stochastic depth: zero a residual branch for a random subset of samples during training."""

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = rate

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


class Mlp(nn.Module):
    """Linear -> GELU -> Linear."""

    def __init__(self, dim: int, hidden: int, dim_out: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim_out)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class PatchEmbed(nn.Module):
    """Strided conv stem: images (B, 3, H, W) -> tokens (B, h*w, C), (h, w)."""

    def __init__(self, in_chans: int, dim: int, kernel: int, stride: int, padding: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, kernel, stride, padding)

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        y = self.proj(x.contiguous(memory_format=torch.channels_last))
        return y.flatten(2).transpose(1, 2), (y.shape[-2], y.shape[-1])


class MultiScaleBlock(nn.Module):
    """One MViTv2 block: pooling attention and MLP, each with a (pooled / projected) residual."""

    def __init__(
        self,
        cfg: MViTv2Config,
        dim: int,
        dim_out: int,
        num_heads: int,
        feat_size: int,
        stride_q: int,
        stride_kv: int,
        drop_path: float,
    ) -> None:
        super().__init__()
        self.num_prefix_tokens = cfg.num_prefix_tokens
        self.norm1 = nn.LayerNorm(dim, eps=cfg.norm_eps)
        widen = dim != dim_out
        self.shortcut_proj_attn = nn.Linear(dim, dim_out) if widen and cfg.expand_attn else None
        self.skip_pool = (stride_q + 1, stride_q, (stride_q + 1) // 2) if stride_q > 1 else None
        att_dim = dim_out if cfg.expand_attn else dim
        self.attn = PoolingAttention(
            dim,
            att_dim,
            num_heads,
            feat_size,
            kernel=cfg.pool_kernel,
            stride_q=(stride_q, stride_q),
            stride_kv=(stride_kv, stride_kv),
            qkv_bias=cfg.qkv_bias,
            residual_pooling=cfg.residual_pooling,
            rel_pos=cfg.rel_pos,
            norm_eps=cfg.norm_eps,
            num_prefix_tokens=cfg.num_prefix_tokens,
            scca=cfg.scca,
        )
        self.drop_path1 = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(att_dim, eps=cfg.norm_eps)
        self.shortcut_proj_mlp = nn.Linear(dim, dim_out) if widen and not cfg.expand_attn else None
        self.mlp = Mlp(att_dim, int(att_dim * cfg.mlp_ratio), dim_out)
        self.drop_path2 = DropPath(drop_path)

    def _pool_shortcut(self, x: Tensor, size: tuple[int, int]) -> Tensor:
        """Max-pool the patch rows of the residual like the queries; prefix rows pass through."""
        if self.skip_pool is None:
            return x
        n = self.num_prefix_tokens
        b, _, c = x.shape
        maps = x[:, n:].reshape(b, size[0], size[1], c).permute(0, 3, 1, 2)
        maps = maps.contiguous(memory_format=torch.channels_last)
        pooled = F.max_pool2d(maps, *self.skip_pool).permute(0, 2, 3, 1).reshape(b, -1, c)
        return torch.cat([x[:, :n], pooled], dim=1) if n else pooled

    def forward(self, x: Tensor, size: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        """x: (B, N + H*W, dim) -> (B, N + H'*W', dim_out), (H', W')."""
        x_norm = self.norm1(x)
        shortcut = x if self.shortcut_proj_attn is None else self.shortcut_proj_attn(x_norm)
        shortcut = self._pool_shortcut(shortcut, size)
        scit = x_norm[:, self.num_prefix_tokens - 1] if self.attn.uses_scit else None
        y, new_size = self.attn(x_norm, size, scit)
        x = shortcut + self.drop_path1(y)
        x_norm = self.norm2(x)
        shortcut = x if self.shortcut_proj_mlp is None else self.shortcut_proj_mlp(x_norm)
        return shortcut + self.drop_path2(self.mlp(x_norm)), new_size


# On CPU, a block whose batch holds more tokens than this runs in micro-batches of at most this
# many tokens: the same result, but the big early-stage activations stay in cache (measured on
# this 2-core AMX CPU: about 1.3x faster at batch 32 for "s"). 0 disables it.
CPU_TOKEN_BUDGET = 16 * 784


class MViTv2Stage(nn.Module):
    """The blocks of one stage (a ModuleList named ``blocks`` as in timm)."""

    def __init__(self, blocks: list[MultiScaleBlock]) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(blocks)
        self.grad_checkpointing = False
        self.cpu_token_budget = CPU_TOKEN_BUDGET

    def _block(self, block: MultiScaleBlock, x: Tensor, size: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        if self.grad_checkpointing and x.requires_grad:
            return checkpoint(block, x, size, use_reentrant=False)
        return block(x, size)

    def forward(self, x: Tensor, size: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        for block in self.blocks:
            b, length, _ = x.shape
            budget = self.cpu_token_budget
            if budget and x.device.type == "cpu" and b > 1 and b * length > budget:
                parts = [self._block(block, chunk, size) for chunk in x.split(max(1, budget // length))]
                x, size = torch.cat([part[0] for part in parts]), parts[0][1]
            else:
                x, size = self._block(block, x, size)
        return x, size


class PrefixTokenError(ValueError):
    """Prefix tokens of the wrong shape or count."""


class InputSizeError(ValueError):
    """Images whose shape does not match the configured input."""


class MViTv2(nn.Module):
    """MViTv2 encoder: images (B, 3, S, S) plus N prefix tokens -> final-normalised tokens.

    Prefix tokens have embed_dim (stage-0) channels; outputs have num_features channels.
    """

    def __init__(self, cfg: MViTv2Config) -> None:
        super().__init__()
        self.config = cfg
        self.num_prefix_tokens = cfg.num_prefix_tokens
        self.embed_dim = cfg.embed_dim
        self.num_features = cfg.num_features
        if cfg.stem == "conv":
            self.patch_embed: nn.Module = PatchEmbed(
                cfg.in_chans, cfg.embed_dim, cfg.patch_kernel, cfg.patch_stride, cfg.patch_padding
            )
        else:
            self.patch_embed = CnnPatchEmbed(cfg.stem, cfg.embed_dim)
        self.feat_size = (cfg.img_size // cfg.patch_stride,) * 2  # patch map entering stage 0
        # Patch tokens only: prefix tokens carry their own (learned) embeddings.
        num_patches = self.feat_size[0] * self.feat_size[1]
        self.pos_embed = nn.Parameter(torch.zeros(1, num_patches, cfg.embed_dim)) if cfg.abs_pos else None

        total = sum(cfg.depths)
        rates = [cfg.drop_path * i / max(total - 1, 1) for i in range(total)]
        stages, dim, size, idx = [], cfg.embed_dim, self.feat_size[0], 0
        for i, depth in enumerate(cfg.depths):
            stage_dim = cfg.stage_dims[i] if cfg.expand_attn else cfg.stage_dims[min(i + 1, cfg.num_stages - 1)]
            stride_q, stride_kv = cfg.stage_strides[i]
            blocks = []
            for j in range(depth):
                if cfg.expand_attn:
                    dim_out = stage_dim
                else:  # the last block of a stage widens the MLP to the next stage's width
                    dim_out = stage_dim if j == depth - 1 else dim
                blocks.append(
                    MultiScaleBlock(
                        cfg, dim, dim_out, cfg.stage_heads[i], size,
                        stride_q if j == 0 else 1, stride_kv, rates[idx],
                    )
                )
                dim, idx = dim_out, idx + 1
                if j == 0:
                    size //= stride_q
            stages.append(MViTv2Stage(blocks))
        self.stages = nn.ModuleList(stages)
        self.out_size = (size, size)
        self.norm = nn.LayerNorm(dim, eps=cfg.norm_eps)
        self.apply(_init_weights)
        if self.pos_embed is not None:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)
        for module in self.modules():
            if isinstance(module, (AttnSCCA, ConvSCCA)):
                module.reset_parameters()  # identity at init (see scca.py)

    def set_cpu_token_budget(self, tokens: int) -> None:
        """Micro-batch blocks on CPU above this many tokens per call (0: never); see CPU_TOKEN_BUDGET."""
        for stage in self.stages:
            stage.cpu_token_budget = tokens

    def set_grad_checkpointing(self, enable: bool = True) -> None:
        """Recompute each block in the backward pass instead of storing its activations."""
        for stage in self.stages:
            stage.grad_checkpointing = enable

    def forward_features(self, images: Tensor, prefix_tokens: Tensor | None = None) -> Tensor:
        """images (B, in_chans, S, S); prefix_tokens (B, N, embed_dim), (N, embed_dim) or None.

        Returns the final-normalised tokens (B, N + h*w, num_features), prefix tokens first.
        """
        cfg = self.config
        if images.ndim != 4 or images.shape[1] != cfg.in_chans or images.shape[-2:] != (cfg.img_size,) * 2:
            raise InputSizeError(
                f"images must be (B, {cfg.in_chans}, {cfg.img_size}, {cfg.img_size}), got {tuple(images.shape)}"
            )
        x, size = self.patch_embed(images)
        if self.pos_embed is not None:
            x = x + self.pos_embed
        n = self.num_prefix_tokens
        if n:
            x = torch.cat([self._check_prefix(prefix_tokens, x), x], dim=1)
        elif prefix_tokens is not None and prefix_tokens.numel():
            raise PrefixTokenError(
                f"this backbone was built with num_prefix_tokens=0 but got prefix tokens {tuple(prefix_tokens.shape)}"
            )
        for stage in self.stages:
            x, size = stage(x, size)
        return self.norm(x)

    def forward(self, images: Tensor, prefix_tokens: Tensor | None = None) -> Tensor:
        """Same as forward_features."""
        return self.forward_features(images, prefix_tokens)

    def _check_prefix(self, prefix: Tensor | None, patches: Tensor) -> Tensor:
        """Validate prefix tokens and return them as (B, N, C0) in the patch tokens' dtype."""
        n, c, b = self.num_prefix_tokens, self.embed_dim, patches.shape[0]
        if prefix is None:
            raise PrefixTokenError(f"this backbone needs {n} prefix tokens of {c} channels, got None")
        if prefix.ndim == 2:
            prefix = prefix.unsqueeze(0).expand(b, -1, -1)
        if prefix.ndim != 3 or prefix.shape[0] != b or prefix.shape[1:] != (n, c):
            raise PrefixTokenError(
                f"prefix tokens must be ({b}, {n}, {c}) or ({n}, {c}), got {tuple(prefix.shape)}"
            )
        return prefix.to(patches.dtype)


def _init_weights(module: nn.Module) -> None:
    """timm / MViTv2 init: truncated-normal linear weights (std 0.02), zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def build_backbone(variant: str, num_prefix_tokens: int = 0, **overrides: Any) -> MViTv2:
    """The MViTv2 encoder VARIANTS[variant] with N prefix tokens and field overrides."""
    return MViTv2(get_config(variant, num_prefix_tokens=num_prefix_tokens, **overrides))
