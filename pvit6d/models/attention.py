"""Pooling attention of MViTv2 (Li et al., CVPR 2022) with N prefix tokens, through SDPA.

Tokens are (B, N + H*W, C): N prefix tokens first, then the H x W patch map in row-major order.
Queries, keys and values come from one fused linear layer; the patch rows of each are pooled by a
depthwise strided conv (shared by the heads), all rows (prefix included) are LayerNorm-ed. Prefix
rows are never pooled and get no relative-position term. The decomposed relative-position term

    bias[(y, x), (y', x')] = q_(y,x) . R_h[y, y'] + q_(y,x) . R_w[x, x']

is passed to torch.nn.functional.scaled_dot_product_attention as an additive float mask, with zero
rows and columns for prefix tokens. Residual pooling adds the pooled queries to the output.
Parameter names and semantics equal timm's ``MultiScaleAttention`` (conv mode, pool_first=False).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .pooling import depthwise_pool, pooled_size
from .scca import make_scca, scca_targets


class RelPosSizeError(ValueError):
    """A feature-map size whose relative distances do not fit the relative-position tables."""


def rel_pos_index(q_len: int, k_len: int) -> Tensor:
    """Table index of every (query, key) pair along one axis, (q_len, k_len) int64.

    Distances are measured on the finer of the two grids (the coarser one is scaled up), then
    shifted to be non-negative, as in MViTv2.
    """
    q_ratio = max(k_len / q_len, 1.0)
    k_ratio = max(q_len / k_len, 1.0)
    q_pos, k_pos = torch.arange(q_len, device="cpu"), torch.arange(k_len, device="cpu")
    dist = q_pos[:, None] * q_ratio - k_pos[None, :] * k_ratio
    return (dist + (k_len - 1) * k_ratio).long()


MASK_ALIGN = 16  # mask rows are padded to a multiple of this many elements (GPU SDPA kernels want it)


def rel_pos_expander(k_size: tuple[int, int], num_prefix_tokens: int = 0) -> Tensor:
    """0/1 matrix E (kh + kw, M) with [t_h, t_w] @ E = t_h[ky] + t_w[kx] in column N + ky*kw + kx.

    The first N columns (prefix keys) are zero, as are the padding columns up to M, the next
    multiple of MASK_ALIGN >= N + kh*kw. One GEMM with E builds the additive mask far faster than
    a broadcast add (notably in bf16 on CPU) and is exact.
    """
    kh, kw = k_size
    width = num_prefix_tokens + kh * kw
    e = torch.zeros(kh + kw, kh, kw, device="cpu")
    rows_h, rows_w = torch.arange(kh, device="cpu"), torch.arange(kw, device="cpu")
    e[rows_h, rows_h, :] = 1.0
    e[kh + rows_w, :, rows_w] = 1.0
    out = torch.zeros(kh + kw, -(-width // MASK_ALIGN) * MASK_ALIGN, device="cpu")
    out[:, num_prefix_tokens:width] = e.reshape(kh + kw, kh * kw)
    return out


def decomposed_rel_pos_bias(
    q: Tensor,
    q_size: tuple[int, int],
    table_h: Tensor,
    table_w: Tensor,
    expander: Tensor,
    num_prefix_tokens: int = 0,
) -> Tensor:
    """Additive attention mask with the decomposed relative-position term.

    q: (B, heads, N + qh*qw, C) queries (unscaled; the first N are prefix rows); table_h (qh, kh, C)
    and table_w (qw, kw, C): gathered tables; expander: rel_pos_expander(k_size, N).
    Returns (B, heads, N + qh*qw, N + kh*kw): q . R_h[qy, ky] + q . R_w[qx, kx] for patch pairs,
    zero in prefix rows and columns; its rows are padded in memory to a multiple of MASK_ALIGN.
    """
    n = num_prefix_tokens
    b, heads, _, c = q.shape
    (qh, qw), kh, kw = q_size, table_h.shape[1], table_w.shape[1]
    r = q[:, :, n:].reshape(b, heads, qh, qw, c)
    rel_h = torch.einsum("bnyxc,ykc->bnyxk", r, table_h)
    rel_w = torch.einsum("bnyxc,xkc->bnyxk", r, table_w)
    terms = torch.cat([rel_h, rel_w], dim=-1).reshape(b, heads, qh * qw, kh + kw)
    if n:
        terms = F.pad(terms, (0, 0, n, 0))
    return (terms @ expander.to(device=terms.device, dtype=terms.dtype))[..., : n + kh * kw]


class PoolingAttention(nn.Module):
    """Multi-head pooling attention of one MViTv2 block.

    dim -> dim_out channels; the input map is feat_size x feat_size patch tokens after
    num_prefix_tokens prefix tokens; queries are pooled with stride_q, keys/values with stride_kv.
    scca selects the scene-complexity-conditioned pooling (see scca.py); the SCIT is then passed
    to forward.
    """

    def __init__(
        self,
        dim: int,
        dim_out: int,
        num_heads: int,
        feat_size: int,
        kernel: tuple[int, int] = (3, 3),
        stride_q: tuple[int, int] = (1, 1),
        stride_kv: tuple[int, int] = (1, 1),
        qkv_bias: bool = True,
        residual_pooling: bool = True,
        rel_pos: bool = True,
        norm_eps: float = 1e-6,
        num_prefix_tokens: int = 0,
        scca: str = "none",
    ) -> None:
        super().__init__()
        if dim_out % num_heads:
            raise ValueError(f"dim_out={dim_out} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim_out // num_heads
        self.dim_out = dim_out
        self.num_prefix_tokens = num_prefix_tokens
        self.residual_pooling = residual_pooling
        self.qkv = nn.Linear(dim, 3 * dim_out, bias=qkv_bias)
        self.proj = nn.Linear(dim_out, dim_out)

        hd = self.head_dim
        padding = (kernel[0] // 2, kernel[1] // 2)
        has_pool_q = not (kernel == (1, 1) and stride_q == (1, 1))
        has_pool_kv = not (kernel == (1, 1) and stride_kv == (1, 1))

        def conv(stride: tuple[int, int]) -> nn.Conv2d:
            return nn.Conv2d(hd, hd, kernel, stride=stride, padding=padding, groups=hd, bias=False)

        self.pool_q = conv(stride_q) if has_pool_q else None
        self.norm_q = nn.LayerNorm(hd, eps=norm_eps) if has_pool_q else None
        self.pool_k = conv(stride_kv) if has_pool_kv else None
        self.norm_k = nn.LayerNorm(hd, eps=norm_eps) if has_pool_kv else None
        self.pool_v = conv(stride_kv) if has_pool_kv else None
        self.norm_v = nn.LayerNorm(hd, eps=norm_eps) if has_pool_kv else None

        targets = scca_targets(scca)
        pooling_reduces = {"q": stride_q != (1, 1), "k": stride_kv != (1, 1), "v": stride_kv != (1, 1)}
        self.scca_q = self.scca_k = self.scca_v = None
        for name in targets:
            if pooling_reduces[name]:
                setattr(self, f"scca_{name}", make_scca(scca, dim, dim_out, num_heads, kernel))

        self.q_size = tuple(pooled_size(feat_size, kernel[i], stride_q[i]) for i in range(2))
        self.k_size = tuple(pooled_size(feat_size, kernel[i], stride_kv[i]) for i in range(2))
        self.rel_pos = rel_pos
        if rel_pos:
            # Table length as in MViTv2 / timm (derived from the nominal strided sizes).
            table_len = 2 * max(feat_size // stride_q[1], feat_size // stride_kv[1]) - 1
            self.rel_pos_h = nn.Parameter(torch.zeros(table_len, hd))
            self.rel_pos_w = nn.Parameter(torch.zeros(table_len, hd))
            nn.init.trunc_normal_(self.rel_pos_h, std=0.02)
            nn.init.trunc_normal_(self.rel_pos_w, std=0.02)
            idx_h = rel_pos_index(self.q_size[0], self.k_size[0])
            idx_w = rel_pos_index(self.q_size[1], self.k_size[1])
            if max(int(idx_h.max()), int(idx_w.max())) >= table_len:
                raise RelPosSizeError(
                    f"feature map {feat_size}x{feat_size} pooled to q {self.q_size}, kv {self.k_size} "
                    f"needs relative distances beyond the table of length {table_len}; use an image "
                    "size whose feature maps divide evenly by the strides"
                )
            self.register_buffer("rel_idx_h", idx_h, persistent=False)
            self.register_buffer("rel_idx_w", idx_w, persistent=False)
            self.register_buffer(
                "rel_expander", rel_pos_expander(self.k_size, num_prefix_tokens), persistent=False
            )

    @property
    def uses_scit(self) -> bool:
        """Whether forward needs the SCIT (some pooling of this block is SCCA-conditioned)."""
        return any(m is not None for m in (self.scca_q, self.scca_k, self.scca_v))

    def _pool(
        self,
        t: Tensor,
        size: tuple[int, int],
        pool: nn.Conv2d | None,
        norm: nn.LayerNorm | None,
        scca: nn.Module | None,
        scit: Tensor | None,
    ) -> Tensor:
        """t: (B, heads, N + H*W, hd) -> (B, heads, N + H'*W', hd); prefix rows unpooled, all normed."""
        if pool is None:
            return t
        n = self.num_prefix_tokens
        b, heads, _, hd = t.shape
        patch = t[:, :, n:].reshape(b, heads, size[0], size[1], hd)
        if scca is not None:
            pooled = scca(patch, scit, pool)
        else:
            pooled = depthwise_pool(patch, pool.weight, pool.stride, pool.padding)
        pooled = pooled.reshape(b, heads, -1, hd)
        if n:
            pooled = torch.cat([t[:, :, :n], pooled], dim=2)
        return norm(pooled)

    def forward(
        self, x: Tensor, size: tuple[int, int], scit: Tensor | None = None
    ) -> tuple[Tensor, tuple[int, int]]:
        """x: (B, N + H*W, dim), size (H, W), scit (B, dim) -> (B, N + H'*W', dim_out), (H', W')."""
        b, length, _ = x.shape
        n = self.num_prefix_tokens
        if self.uses_scit and scit is None:
            raise ValueError("this attention has SCCA pooling and needs the SCIT token (scit=None)")
        qkv = self.qkv(x).reshape(b, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q = self._pool(q, size, self.pool_q, self.norm_q, self.scca_q, scit)
        k = self._pool(k, size, self.pool_k, self.norm_k, self.scca_k, scit)
        v = self._pool(v, size, self.pool_v, self.norm_v, self.scca_v, scit)
        q_size = self.q_size

        bias = None
        if self.rel_pos:
            table_h = self.rel_pos_h[self.rel_idx_h]
            table_w = self.rel_pos_w[self.rel_idx_w]
            # q's dtype outside autocast; under autocast SDPA casts q, k, v and the mask alike.
            bias = decomposed_rel_pos_bias(q, q_size, table_h, table_w, self.rel_expander, n)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        if self.residual_pooling:
            out = out + q
        out = out.transpose(1, 2).reshape(b, -1, self.dim_out)
        return self.proj(out), q_size
