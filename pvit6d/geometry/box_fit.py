"""Box fit: move the network's translation so the projected object fits its detection box (torch, batched).

The network is trained on jittered boxes (the bundled model: scale 10 %, shift 15 %), so it cannot rely
on the box's size and reads depth from the crop's content alone. A tight box, such as one made from a
visible mask, holds more: with the estimated rotation R and the object's extreme vertices
(ObjectInfo.hull_points), the projected box of the object at depth z has a size that scales as 1/z. Per
RoI, with the network's pose (R, t):

1. Project those points at (R, t); per image axis a (x, y), k_a = projected size / box size is the
   factor by which t_z would have to grow for the projection to fill the box along a.
2. Occlusion only shrinks a visible box, so the axis with the smaller k_a is the less truncated one:
   k = min(k_x, k_y). An axis whose box touches the image border is cut by it and not used; with both cut
   the RoI is left as it is.
3. The depth moves part of the way, geometrically: t_z' = t_z * k ** w. The weight is
   w = weight * exp(-|log(k_x / k_y)| / aspect_tolerance) when both axes are usable (projected and box
   aspect ratios that disagree mean occlusion or a wrong rotation), else `weight`.
4. The projected centre shifts so the projected box, at the new depth, contains the visible box: per
   axis, centred on it where the projection is the narrower one (on an axis not cut by the border),
   else pushed by the part of the box that sticks out on a side not cut by the border.
5. t is back-projected from the new centre and depth; the caller turns an allocentric rotation with it.

A network with the amodal head also predicts, per side, how far the object's whole projected box reaches
past the visible box (PViT6DOutput.amodal). Given those extensions, steps 1-4 fit the projection to that
whole box, cut to the image, instead of the visible one (which sides the image border cuts is still read
from the visible box): occlusion then no longer passes for distance.

The defaults (weight 0.7, aspect_tolerance 0.15) were chosen on renderings with new seeds (not the
held-out test sets, not the real images); TRAINING.md has the figures, with loose (jittered) boxes too,
where the fit helps less or hurts.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pvit6d.geometry.camera import backproject, project

BORDER_PX = 1.0
"""A box side within this distance of the image border counts as cut by it."""


@dataclass(frozen=True)
class BoxFit:
    """Parameters of the box fit. `weight` 0 keeps the network's depth (the centre still moves so the
    projection contains the box); an estimator made with box_fit=None does no fit at all."""

    weight: float = 0.7
    aspect_tolerance: float = 0.15

    def __post_init__(self) -> None:
        if not 0.0 <= self.weight <= 1.0:
            raise ValueError(f"box fit weight must be in [0, 1], got {self.weight}")
        if not self.aspect_tolerance > 0.0:
            raise ValueError(f"box fit aspect_tolerance must be positive, got {self.aspect_tolerance}")


DEFAULT_BOX_FIT = BoxFit()


def fit_translation_to_box(
    R: torch.Tensor,
    t: torch.Tensor,
    cam_K: torch.Tensor,
    bbox: torch.Tensor,
    image_size: torch.Tensor,
    points: torch.Tensor,
    valid: torch.Tensor,
    fit: BoxFit = DEFAULT_BOX_FIT,
    amodal: torch.Tensor | None = None,
) -> torch.Tensor:
    """The refined translation (B, 3) mm, float64 (see the module docstring).

    R (B, 3, 3) model -> camera; t (B, 3) mm; cam_K (B, 3, 3) px; bbox (B, 4) x, y, w, h px, the visible box;
    image_size (B, 2) width, height px; points (B, N, 3) mm, model frame (hull_points, padded);
    valid (B, N) bool, False for padding; amodal (B, 4) or None: the extensions of the visible box to the
    whole one (left, top, right, bottom, in visible widths or heights; negative values count as 0). A RoI
    without any valid point keeps its t.
    """
    R, t, cam_K, bbox, image_size, points = (
        x.to(torch.float64) for x in (R, t, cam_K, bbox, image_size, points)
    )
    X = points @ R.transpose(-1, -2) + t[:, None, :]  # (B, N, 3) camera frame
    c0 = project(t[:, None, :], cam_K)[:, 0, :]  # (B, 2) projected centre
    uv = project(X, cam_K) - c0[:, None, :]  # (B, N, 2) relative to it
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    m = valid[..., None]
    lo = torch.where(m, uv, inf).amin(1)  # (B, 2) projected box sides, relative to c0
    hi = torch.where(m, uv, -inf).amax(1)

    box_lo, box_size = bbox[:, :2], bbox[:, 2:]
    box_hi = box_lo + box_size
    cut_lo = box_lo <= BORDER_PX
    cut_hi = box_hi >= image_size - BORDER_PX
    cut = cut_lo | cut_hi  # (B, 2)
    if amodal is not None:  # fit to the whole box instead, cut to the image
        ext = amodal.to(torch.float64).clamp_min(0.0)
        box_lo = torch.maximum(box_lo - ext[:, :2] * box_size, torch.zeros_like(box_lo))
        box_hi = torch.minimum(box_hi + ext[:, 2:] * box_size, image_size)
        box_size = box_hi - box_lo
    has_points = valid.any(1)
    k_axis = torch.where(cut | ~has_points[:, None], inf, (hi - lo) / box_size)
    k = k_axis.amin(1)
    usable = torch.isfinite(k) & (k > 0)
    both = ~cut.any(1)
    ratio = torch.log(k_axis[:, 0] / k_axis[:, 1]).abs()
    w = fit.weight * torch.where(both, torch.exp(-ratio / fit.aspect_tolerance), torch.ones_like(k))
    k = torch.where(usable, k, torch.ones_like(k)) ** torch.where(usable, w, torch.zeros_like(w))

    p_lo = c0 + lo / k[:, None]  # projected box at the new depth
    p_hi = c0 + hi / k[:, None]
    centre = ((box_lo + box_hi) - (p_lo + p_hi)) / 2
    push_lo = torch.where((box_lo < p_lo) & ~cut_lo, box_lo - p_lo, torch.zeros_like(p_lo))
    push_hi = torch.where((box_hi > p_hi) & ~cut_hi, box_hi - p_hi, torch.zeros_like(p_hi))
    narrower = (p_hi - p_lo <= box_size) & ~cut
    shift = torch.where(narrower, centre, push_lo + push_hi)
    shift = torch.where(usable[:, None], shift, torch.zeros_like(shift))
    return backproject(c0 + shift, t[:, 2] * k, cam_K)
