"""Transport-neutral request and result types: what REST and gRPC translate to and from.

`build_request` checks the values both transports share (detection count, bbox length, threshold,
camera layout) so the same bad input gets the same code on REST and gRPC. Types (a string where a
number belongs, a missing field) are the transports' own concern.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pvit6d.geometry.crop_views import VIEW_COUNTS
from pvit6d.inference import Detection
from service.errors import invalid

STAGES = ("decode", "preprocess", "queue", "inference", "postprocess")
"""Request stages, in order; their durations partition the request's time in the service."""
MAX_COORDINATE_PX = 1e6
"""Largest |value| of a box coordinate or camera parameter (pixels); beyond it maths overflows."""


@dataclass(frozen=True)
class PoseRequest:
    """One image with its camera and detections.

    image: encoded PNG/JPEG bytes; cam_K (3, 3) float64 px; deadline: time.monotonic() seconds or
    None; min_confidence (a global threshold), min_precision (a stored calibration's per-object
    thresholds; never both), views (crops per detection) and box_fit: None means the server default;
    image_id: echoed back.
    """

    image: bytes
    cam_K: np.ndarray
    detections: tuple[Detection, ...]
    min_confidence: float | None = None
    image_id: str | None = None
    deadline: float | None = None
    transport: str = "internal"
    views: int | None = None
    box_fit: bool | None = None
    min_precision: float | None = None


@dataclass(frozen=True)
class AcceptedPose:
    """A pose at or above its threshold; R (9,) row-major, t (3,) mm, quaternion (4,) w, x, y, z.

    threshold: the one applied (its object's calibrated one, or the global number); calibrated_precision:
    the precision behind a calibrated threshold (None for a global number).
    """

    detection: int
    obj_id: int
    detected_obj_id: int
    confidence: float
    detected_confidence: float
    R: tuple[float, ...]
    t: tuple[float, ...]
    quaternion: tuple[float, ...]
    threshold: float | None = None
    calibrated_precision: float | None = None

    @property
    def t_m(self) -> tuple[float, ...]:
        """Translation in metres."""
        return tuple(v / 1000.0 for v in self.t)


@dataclass(frozen=True)
class RejectedDetection:
    """A detection without an accepted pose: reason below_threshold, not_calibrated (its object has no
    calibrated threshold), unknown_object or box_outside_image.

    obj_id is the refined class for below_threshold and not_calibrated, else the detected one; confidence
    is None when no pose was computed; threshold (None for not_calibrated and when no pose was computed)
    and calibrated_precision as in AcceptedPose.
    """

    detection: int
    obj_id: int
    detected_obj_id: int
    reason: str
    confidence: float | None = None
    threshold: float | None = None
    calibrated_precision: float | None = None


@dataclass
class PoseResult:
    """The answer to one PoseRequest. timings_ms: one entry per STAGES name plus 'total'.

    min_confidence: the global threshold applied, or None when calibrated per-object thresholds applied,
    at min_precision (None for a global threshold).
    """

    poses: list[AcceptedPose]
    rejected: list[RejectedDetection]
    timings_ms: dict[str, float]
    model: dict[str, Any]
    min_confidence: float | None
    image_id: str | None = None
    min_precision: float | None = None
    image: np.ndarray | None = field(default=None, repr=False)  # decoded (H, W, 3) RGB, when asked for
    cam_K: np.ndarray | None = field(default=None, repr=False)


def camera_matrix(fx: Any = None, fy: Any = None, cx: Any = None, cy: Any = None,
                  K: Any = None) -> np.ndarray:
    """(3, 3) float64 from either the four pinhole parameters or a 3x3 (or 9-long row-major) K.

    Only the layout is checked here (code invalid_intrinsics); the values (finite, positive focal
    lengths, non-singular) are checked by the estimator with the same code.
    """
    if K is not None:
        try:
            arr = np.asarray(K, dtype=np.float64)
        except (TypeError, ValueError):
            raise invalid("invalid_intrinsics", f"camera K must be 3x3 numbers, got {K!r}") from None
        if arr.shape == (9,):
            arr = arr.reshape(3, 3)
        if arr.shape != (3, 3):
            raise invalid("invalid_intrinsics", f"camera K must be 3x3 (or 9 row-major values), got shape "
                                                f"{arr.shape}")
        return arr
    values = (fx, fy, cx, cy)
    if any(v is None for v in values):
        raise invalid("invalid_intrinsics", "camera needs fx, fy, cx, cy (pixels) or K (3x3)")
    fx_, fy_, cx_, cy_ = (float(v) for v in values)
    return np.array([[fx_, 0.0, cx_], [0.0, fy_, cy_], [0.0, 0.0, 1.0]])


def build_request(image: bytes, cam_K: np.ndarray, detections: Sequence[tuple[int, Sequence[float], float | None]],
                  *, max_detections: int, min_confidence: float | None = None, image_id: Any = None,
                  deadline: float | None = None, transport: str = "internal", views: int | None = None,
                  box_fit: bool | None = None, min_precision: float | None = None) -> PoseRequest:
    """Check the values of a request and build it. detections: (obj_id, bbox x, y, w, h px, score)."""
    if len(detections) > max_detections:
        raise invalid("too_many_detections",
                      f"{len(detections)} detections in one request; the limit is {max_detections}")
    dets = []
    for i, (obj_id, bbox, score) in enumerate(detections):
        if len(bbox) != 4:
            raise invalid("invalid_box", f"detection {i}: bbox must be 4 numbers [x, y, w, h], got {len(bbox)}")
        if any(abs(float(v)) > MAX_COORDINATE_PX for v in bbox if math.isfinite(float(v))):
            raise invalid("invalid_box", f"detection {i}: bbox values must be within +-{MAX_COORDINATE_PX:.0e} px, "
                                         f"got {[float(v) for v in bbox]}")
        if score is not None and not math.isfinite(score):
            raise invalid("invalid_request", f"detection {i}: score must be a finite number, got {score!r}")
        dets.append(Detection(int(obj_id), tuple(float(v) for v in bbox), None if score is None else float(score)))
    finite = np.isfinite(cam_K)
    if np.any(np.abs(cam_K[finite]) > MAX_COORDINATE_PX):
        raise invalid("invalid_intrinsics", f"camera values must be within +-{MAX_COORDINATE_PX:.0e} px, "
                                            f"got {cam_K.tolist()}")
    if min_confidence is not None and not (0.0 <= min_confidence <= 1.0):
        raise invalid("invalid_min_confidence", f"min_confidence must be in [0, 1], got {min_confidence!r}")
    if min_precision is not None and not (0.0 < min_precision < 1.0):
        raise invalid("invalid_min_precision", f"min_precision must be in (0, 1) (one of the model's calibrated "
                                               f"precisions, GET /v1/model), got {min_precision!r}")
    if min_confidence is not None and min_precision is not None:
        raise invalid("conflicting_thresholds", "give min_confidence (one threshold for every object) or "
                                                "min_precision (the calibrated per-object thresholds), not both")
    if views is not None and views not in VIEW_COUNTS:
        raise invalid("invalid_views", f"views must be one of {', '.join(map(str, VIEW_COUNTS))} (crops per "
                                       f"detection), got {views!r}")
    return PoseRequest(image=image, cam_K=cam_K, detections=tuple(dets), min_confidence=min_confidence,
                       image_id=None if image_id is None else str(image_id), deadline=deadline,
                       transport=transport, views=views, box_fit=box_fit, min_precision=min_precision)
