"""Test-time crop views: several crops of one detection, their poses combined into one (torch, batched).

The network is trained on boxes jittered in scale and position, so a crop of the same detection
with the box moved a little is as valid an input as the box itself, and its estimate errs a little
differently. With `views.count` > 1 the estimator crops each detection `count` times (`view_boxes`),
runs them in one batch and combines the poses (`combine_view_poses`):

- the rotation: each view's pose is first replaced by its symmetric copy nearest in angle to the
  first (unmoved) view's, so that symmetric estimates that look alike are not averaged across
  symmetry copies (a symmetry's offset moves the view's translation with it); then the chordal mean
  (the rotation nearest, in Frobenius norm, to the mean matrix, by SVD);
- the translation: per camera coordinate, the median over the views (robust to one bad crop);
- the confidence (in the estimator): the mean of the views' scores.

The box fit, if any, then runs once on the combined pose with the detection's own box. The cost is
`count` crops per detection. The default of `pvit6d evaluate` and the service is one view; the
pattern and its figures (renderings with new seeds, chosen there; the held-out sets and real images
measured once) are in TRAINING.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

VIEW_COUNTS = (1, 3, 5, 7)
"""1: the box itself; 3: and the box scaled by 1 +- scale; 5: and the box shifted by +- shift of its
width along x and of its height along y; 7: all of these."""


@dataclass(frozen=True)
class CropViews:
    """How many crops per detection (`count`, one of VIEW_COUNTS), and how far the moved ones are moved:
    `shift` as a fraction of the box's width (x) and height (y), `scale` as a fraction of its size."""

    count: int = 1
    shift: float = 0.1
    scale: float = 0.1

    def __post_init__(self) -> None:
        if self.count not in VIEW_COUNTS:
            raise ValueError(f"test-time view count must be one of {VIEW_COUNTS}, got {self.count!r}")
        if not 0.0 < self.shift < 0.5:
            raise ValueError(f"test-time view shift must be in (0, 0.5), got {self.shift}")
        if not 0.0 < self.scale < 0.5:
            raise ValueError(f"test-time view scale must be in (0, 0.5), got {self.scale}")


SINGLE_VIEW = CropViews()


def view_boxes(bbox: np.ndarray, views: CropViews) -> np.ndarray:
    """The (count, 4) boxes (x, y, w, h, px) of one detection box (4,); the first is the box itself."""
    x, y, w, h = (float(v) for v in bbox)
    moves = [(0.0, 0.0, 1.0)]  # (centre shift along x in widths, along y in heights, size factor)
    if views.count in (3, 7):
        moves += [(0.0, 0.0, 1.0 + views.scale), (0.0, 0.0, 1.0 - views.scale)]
    if views.count in (5, 7):
        s = views.shift
        moves += [(s, 0.0, 1.0), (-s, 0.0, 1.0), (0.0, s, 1.0), (0.0, -s, 1.0)]
    cx, cy = x + w / 2, y + h / 2
    return np.array([(cx + dx * w - f * w / 2, cy + dy * h - f * h / 2, f * w, f * h) for dx, dy, f in moves])


def combine_view_poses(
    R: torch.Tensor, t: torch.Tensor, sym_R: torch.Tensor, sym_t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One pose per detection from its views' poses.

    R: (B, V, 3, 3) and t: (B, V, 3) mm, the V views of B detections, view 0 the reference;
    sym_R: (B, S, 3, 3) and sym_t: (B, S, 3) mm, each detection's object's symmetries (R_s, t_s),
    identity first (pad with identities; S = 1 for an object without symmetries). Each view's pose
    (R_v, t_v) is replaced by its symmetric copy (R_v R_s, R_v t_s + t_v) nearest in angle to view 0.
    Returns R (B, 3, 3), the chordal mean, and t (B, 3) mm, the per-coordinate median (for even V the
    lower of the two middle values).
    """
    if R.ndim != 4 or R.shape[-2:] != (3, 3) or t.shape != R.shape[:2] + (3,):
        raise ValueError(f"R must be (B, V, 3, 3) and t (B, V, 3), got {tuple(R.shape)} and {tuple(t.shape)}")
    if sym_R.ndim != 4 or sym_R.shape[0] != R.shape[0] or sym_R.shape[-2:] != (3, 3) \
            or sym_t.shape != sym_R.shape[:2] + (3,):
        raise ValueError(f"sym_R must be (B, S, 3, 3) and sym_t (B, S, 3) with B = {R.shape[0]}, "
                         f"got {tuple(sym_R.shape)} and {tuple(sym_t.shape)}")
    candidates = torch.einsum("bvij,bsjk->bvsik", R, sym_R)  # (B, V, S, 3, 3): R_v R_s
    # trace(R_0^T R_v R_s) is largest for the copy nearest in angle to view 0
    best = torch.einsum("bij,bvsij->bvs", R[:, 0], candidates).argmax(dim=2)  # (B, V)
    index = best[:, :, None, None, None].expand(-1, -1, 1, 3, 3)
    aligned_R = candidates.gather(2, index).squeeze(2)  # (B, V, 3, 3)
    t_s = sym_t.gather(1, best[:, :, None].expand(-1, -1, 3))  # (B, V, 3)
    aligned_t = torch.einsum("bvij,bvj->bvi", R, t_s) + t
    U, _, Vh = torch.linalg.svd(aligned_R.mean(dim=1))
    d = torch.sign(torch.linalg.det(U @ Vh))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    return U @ D @ Vh, aligned_t.median(dim=1).values
