"""Where the pose error comes from: each scored estimate's error split into its parts.

For a target with an assigned estimate (R_est, t_est) and the GT instance it was scored against
(R_gt, t_gt), with d the object diameter (mm):

- lateral_d:    |(t_est - t_gt)_xy| / d, the error across the line of sight (camera x, y);
- depth_d:      |t_est_z - t_gt_z| / d, the error along it;
- rotation_deg: the angle of R_est^T R_gt S, the smallest over the object's symmetries S (degrees);
- passes_with_gt_t: ADD(-S) < 0.1 d for (R_est, t_gt), i.e. whether the rotation alone would pass;
- passes_with_gt_R: the same for (R_gt, t_est), whether the translation alone would pass;
- depth_rel:    (t_est_z - t_gt_z) / t_gt_z, the signed relative depth error (> 0: too far).

`summarize` reports, per object and over all, the medians of the first three and the two recalls in
percent, over the targets that had an estimate (targets without one are counted apart), and the percent
of estimates turned the wrong way (rotation_deg > FLIP_DEG): flips, mostly across a near-symmetry that
the object's declared symmetries do not cover (a median does not show them until they are half).
Where each target's visible fraction is known, "all" also holds `depth_bias_by_visib`: the median
signed depth_rel of the targets in each band of VISIB_BANDS, a bias that occlusion brings and the
unsigned medians hide.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pvit6d.geometry.rotation import geodesic_angle
from pvit6d.metrics import RECALL_DIAMETER_FRACTION, add_or_adds_error
from pvit6d.objects import ObjectInfo

FLIP_DEG = 90.0  # a rotation error above this (symmetries taken out) counts as a flip
VISIB_BANDS = ((0.0, 0.5), (0.5, 0.9), (0.9, 1.0))  # visible fraction [from, to); the last one includes 1.0


@dataclass(frozen=True)
class PoseErrors:
    obj_id: int
    lateral_d: float
    depth_d: float
    rotation_deg: float
    passes_with_gt_t: bool
    passes_with_gt_R: bool
    depth_rel: float
    visib_fract: float | None = None


def symmetric_rotation_angle(obj: ObjectInfo, R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Degrees in [0, 180]: min over the object's symmetry rotations S of angle(R_est, R_gt S)."""
    R_sym = torch.from_numpy(np.asarray(R_gt, np.float64) @ obj.sym_R)  # (S, 3, 3)
    angles = geodesic_angle(torch.from_numpy(np.asarray(R_est, np.float64)), R_sym)
    return float(torch.rad2deg(angles.min()))


def pose_errors(obj: ObjectInfo, R_est: Any, t_est: Any, R_gt: Any, t_gt: Any,
                visib_fract: float | None = None) -> PoseErrors:
    """Split one estimate's error; R (3, 3), t (3,) mm; `obj` needs its mesh vertices (ADD(-S));
    visib_fract: the GT instance's visible fraction in [0, 1], where known."""
    if obj.vertices is None:
        raise ValueError(f"object {obj.obj_id} has no mesh vertices loaded; load the registry with meshes")
    R_est, R_gt = np.asarray(R_est, np.float64), np.asarray(R_gt, np.float64)
    t_est, t_gt = np.asarray(t_est, np.float64).reshape(3), np.asarray(t_gt, np.float64).reshape(3)
    d = obj.diameter
    threshold = RECALL_DIAMETER_FRACTION * d
    dt = t_est - t_gt
    return PoseErrors(
        obj_id=obj.obj_id,
        lateral_d=float(np.linalg.norm(dt[:2]) / d),
        depth_d=float(abs(dt[2]) / d),
        rotation_deg=symmetric_rotation_angle(obj, R_est, R_gt),
        passes_with_gt_t=add_or_adds_error(R_est, t_gt, R_gt, t_gt, obj.vertices, obj.symmetric) < threshold,
        passes_with_gt_R=add_or_adds_error(R_gt, t_est, R_gt, t_gt, obj.vertices, obj.symmetric) < threshold,
        depth_rel=float(dt[2] / t_gt[2]),
        visib_fract=None if visib_fract is None else float(visib_fract),
    )


def depth_bias_by_visib(errors: Sequence[PoseErrors]) -> list[dict[str, Any]] | None:
    """Per band of VISIB_BANDS: {visib_from, visib_to, n, median_depth_rel (None if n is 0)}; None unless
    every estimate has its visible fraction."""
    if not errors or any(e.visib_fract is None for e in errors):
        return None
    bands = []
    for k, (lo, hi) in enumerate(VISIB_BANDS):
        last = k == len(VISIB_BANDS) - 1
        inside = [e.depth_rel for e in errors if lo <= e.visib_fract < hi or (last and e.visib_fract == hi)]
        median = round(float(np.median(inside)), 4) if inside else None
        bands.append({"visib_from": lo, "visib_to": hi, "n": len(inside), "median_depth_rel": median})
    return bands


def _summary(errors: Sequence[PoseErrors], n_targets: int) -> dict[str, Any]:
    n = len(errors)

    def median(values: list[float]) -> float | None:
        return round(float(np.median(values)), 4) if values else None

    def percent(flags: list[bool]) -> float | None:
        return round(100.0 * sum(flags) / n, 2) if n else None

    return {
        "n_targets": n_targets,
        "n_with_estimate": n,
        "median_lateral_d": median([e.lateral_d for e in errors]),
        "median_depth_d": median([e.depth_d for e in errors]),
        "median_rotation_deg": median([e.rotation_deg for e in errors]),
        "recall_with_gt_t": percent([e.passes_with_gt_t for e in errors]),
        "recall_with_gt_R": percent([e.passes_with_gt_R for e in errors]),
        "flipped_pct": percent([e.rotation_deg > FLIP_DEG for e in errors]),
    }


def summarize(errors: Sequence[PoseErrors], n_targets: dict[int, int]) -> dict[str, Any]:
    """{"all": {...}, "per_object": {"<obj_id>": {...}}}; n_targets: {obj_id: targets, with or without estimate}.

    Each entry: n_targets, n_with_estimate, median_lateral_d, median_depth_d, median_rotation_deg,
    recall_with_gt_t, recall_with_gt_R and flipped_pct (percent of n_with_estimate); None where there is
    no estimate. "all" adds depth_bias_by_visib where every estimate has its visible fraction.
    """
    per_object = {
        str(obj_id): _summary([e for e in errors if e.obj_id == obj_id], n)
        for obj_id, n in sorted(n_targets.items())
    }
    overall = _summary(list(errors), sum(n_targets.values()))
    bands = depth_bias_by_visib(errors)
    if bands is not None:
        overall["depth_bias_by_visib"] = bands
    return {"all": overall, "per_object": per_object}


def format_breakdown(summary: dict[str, Any]) -> str:
    """Human-readable table of `summarize`'s output."""

    def cell(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    rows = [f"{'obj':>5} {'with est':>8} {'lateral/d':>9} {'depth/d':>8} {'rot deg':>8} "
            f"{'ADD|gt t %':>10} {'ADD|gt R %':>10} {'flipped %':>9}"]
    for name, s in [*summary["per_object"].items(), ("all", summary["all"])]:
        rows.append(f"{name:>5} {s['n_with_estimate']:>8} {cell(s['median_lateral_d'], '.3f'):>9} "
                    f"{cell(s['median_depth_d'], '.3f'):>8} {cell(s['median_rotation_deg'], '.1f'):>8} "
                    f"{cell(s['recall_with_gt_t'], '.2f'):>10} {cell(s['recall_with_gt_R'], '.2f'):>10} "
                    f"{cell(s['flipped_pct'], '.2f'):>9}")
    bands = summary["all"].get("depth_bias_by_visib")
    if bands:
        rows.append("median signed depth error (z_est - z_gt) / z_gt by visible fraction: " + ", ".join(
            f"{b['visib_from']:.1f}-{b['visib_to']:.1f}: {cell(b['median_depth_rel'], '+.2%')} (n {b['n']})"
            for b in bands))
    return "\n".join(rows)
