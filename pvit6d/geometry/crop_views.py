"""Test-time crop views: several crops of one detection, their poses combined into one (torch, batched).

The network is trained on boxes jittered in scale and position and on objects in any orientation, so
a crop of the same detection with the box moved a little, or turned a little in the image plane, is an
input it knows, and its estimate errs a little differently. With `views.count` > 1 the estimator crops
each detection `count` times (`view_boxes`; turned crops by `turn_crop_affine`), runs them in one batch,
turns the outputs of turned crops back (`undo_crop_turn`) and combines the poses (`combine_view_poses`):

- the rotation: each view's pose is first replaced by its symmetric copy nearest in angle to the
  first (unmoved) view's, so that symmetric estimates that look alike are not averaged across
  symmetry copies (a symmetry's offset moves the view's translation with it); then the chordal mean
  (the rotation nearest, in Frobenius norm, to the mean matrix, by SVD);
- the translation: per camera coordinate, the median over the views (robust to one bad crop);
- the confidence (in the estimator): the mean of the views' scores.

The box fit, if any, then runs once on the combined pose with the detection's own box. The cost is
`count` crops per detection. The default of `pvit6d evaluate` and the service is one view; the
patterns and their figures (chosen on renderings with new seeds; the held-out sets and real images
measured after) are in TRAINING.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pvit6d.geometry.rotation import matrix_to_rotation_6d, rotation_6d_to_matrix

VIEW_COUNTS = (1, 3, 5, 9)
"""1: the box itself; 3: and its crop turned in the image plane by +- angle; 5: and the box scaled by
1 +- scale; 9: and the box shifted by +- shift of its width along x and of its height along y."""


@dataclass(frozen=True)
class CropViews:
    """How many crops per detection (`count`, one of VIEW_COUNTS) and how far the moved ones are moved:
    `angle` in degrees, `scale` as a fraction of the box's size, `shift` as a fraction of its width (x)
    and height (y)."""

    count: int = 1
    angle: float = 15.0
    scale: float = 0.1
    shift: float = 0.1

    def __post_init__(self) -> None:
        if self.count not in VIEW_COUNTS:
            raise ValueError(f"test-time view count must be one of {VIEW_COUNTS}, got {self.count!r}")
        if not 0.0 < self.angle <= 45.0:
            raise ValueError(f"test-time view angle must be in (0, 45] degrees, got {self.angle}")
        if not 0.0 < self.scale < 0.5:
            raise ValueError(f"test-time view scale must be in (0, 0.5), got {self.scale}")
        if not 0.0 < self.shift < 0.5:
            raise ValueError(f"test-time view shift must be in (0, 0.5), got {self.shift}")


SINGLE_VIEW = CropViews()


def view_boxes(bbox: np.ndarray, views: CropViews) -> tuple[np.ndarray, np.ndarray]:
    """The (count, 4) boxes (x, y, w, h, px) and (count,) in-plane turns (radians) of the crops of one
    detection box (4,); the first is the box itself (its very values), unturned."""
    x, y, w, h = (float(v) for v in bbox)
    a = math.radians(views.angle)
    moves = [(0.0, 0.0, 1.0, 0.0)]  # (centre shift along x in widths, along y in heights, size factor, turn)
    if views.count >= 3:
        moves += [(0.0, 0.0, 1.0, a), (0.0, 0.0, 1.0, -a)]
    if views.count >= 5:
        moves += [(0.0, 0.0, 1.0 + views.scale, 0.0), (0.0, 0.0, 1.0 - views.scale, 0.0)]
    if views.count >= 9:
        s = views.shift
        moves += [(s, 0.0, 1.0, 0.0), (-s, 0.0, 1.0, 0.0), (0.0, s, 1.0, 0.0), (0.0, -s, 1.0, 0.0)]
    cx, cy = x + w / 2, y + h / 2
    boxes = [(x, y, w, h)] + [(cx + dx * w - f * w / 2, cy + dy * h - f * h / 2, f * w, f * h)
                              for dx, dy, f, _ in moves[1:]]
    return np.array(boxes), np.array([m[3] for m in moves])


def turn_crop_affine(A: np.ndarray, angle: float, out_size: int) -> np.ndarray:
    """The (2, 3) crop affine A (image px -> crop px, geometry/roi.py) followed by a turn of the crop by
    `angle` radians about its centre ((out_size - 1) / 2 in both axes, the RoI centre's pixel), in crop
    pixel axes (x right, y down): a crop point at offset d from the centre moves to Rot2(angle) d, with
    Rot2 = [[cos, -sin], [sin, cos]]."""
    c, s = math.cos(angle), math.sin(angle)
    m = (out_size - 1) / 2
    T = np.array([[c, -s, m - (c - s) * m], [s, c, m - (s + c) * m], [0.0, 0.0, 1.0]])
    return (T @ np.vstack([A, [0.0, 0.0, 1.0]]))[:2]


def undo_crop_turn(
    rot6d: torch.Tensor, gamma: torch.Tensor, angle: torch.Tensor, axis: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's outputs for turned crops, turned back to those of the unturned crop.

    A crop turned by `angle` (as `turn_crop_affine`) shows the scene as a camera rolled about the
    viewing ray through the RoI centre would: the rotation it sees is R' = R_axis(angle) R and the
    SITP centre offset d' = Rot2(angle) d. rot6d: (N, 6), gamma: (N, 3) (offsets, depth code),
    angle: (N,) radians, axis: (N, 3) unit roll axis in the frame of the predicted rotation ((0, 0, 1) for
    an allocentric rotation; the ray through the RoI centre for an egocentric one). Returns the (N, 6)
    and (N, 3) of the unturned crop, float64; the depth code is unchanged.
    """
    angle, axis = angle.to(torch.float64), axis.to(torch.float64)  # in float64, like decode_poses
    c, s = torch.cos(angle), torch.sin(angle)
    k = axis / axis.norm(dim=-1, keepdim=True)
    cross = torch.zeros(angle.shape + (3, 3), dtype=k.dtype)
    cross[..., 0, 1], cross[..., 0, 2], cross[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    cross = cross - cross.transpose(-1, -2)
    eye = torch.eye(3, dtype=k.dtype)
    roll = eye + s[..., None, None] * cross + (1 - c)[..., None, None] * (cross @ cross)  # Rodrigues
    R = roll.transpose(-1, -2) @ rotation_6d_to_matrix(rot6d.to(k.dtype))
    d = gamma[..., :2].to(k.dtype)
    back = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)
    return matrix_to_rotation_6d(R), torch.cat([back, gamma[..., 2:].to(k.dtype)], dim=-1)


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
