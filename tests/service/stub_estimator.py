"""A stand-in for PoseEstimator with a fixed service time, for tests where timing or control matters.

It honours the estimator contract the engine relies on (prepare -> RoIs + rejections, predict ->
one PoseEstimate per RoI, in order) without a network: the "pose" of a RoI is the identity rotation
at a depth made from its box, so results are checkable. Hooks: `gate` (predict waits on it),
`fail_every` (every n-th batch raises), `hang_s` (a batch sleeps that long), `seen` (every RoI
that reached predict). `confidences` ({obj_id: score}) overrides `confidence` per object and
`calibration` (a CalibrationSet) stands for the checkpoint's, so thresholds can be checked exactly.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from pvit6d.inference import InvalidInputError, PoseEstimate, Rejection
from pvit6d.objects import ObjectInfo, ObjectRegistry


@dataclass(frozen=True)
class StubRoI:
    detection: int
    obj_id: int
    obj_index: int
    bbox: tuple[float, float, float, float]
    tag: Any = None  # free for tests (which request a RoI came from)


def stub_objects() -> ObjectRegistry:
    return ObjectRegistry([
        ObjectInfo(obj_id=1, name="box_a", diameter=74.8, extent=(60.0, 40.0, 20.0), box_min=(-30.0, -20.0, -10.0)),
        ObjectInfo(obj_id=2, name="box_b", diameter=65.6, extent=(50.0, 30.0, 30.0), box_min=(-25.0, -15.0, -15.0)),
    ])


class StubEstimator:
    def __init__(self, service_time_s: float = 0.0, per_roi_s: float = 0.0, confidence: float = 0.8,
                 warmup_gate: threading.Event | None = None) -> None:
        self.device = SimpleNamespace(type="cpu")
        self.objects = stub_objects()
        self.service_time_s = service_time_s
        self.per_roi_s = per_roi_s
        self.confidence = confidence
        self.warmup_gate = warmup_gate
        self.gate: threading.Event | None = None
        self.fail_every = 0
        self.hang_s = 0.0
        self.batches: list[int] = []
        self.seen: list[Any] = []
        self.last_options: dict[str, Any] | None = None  # views and box_fit of the last prepare
        self.confidences: dict[int, float] = {}
        self.calibration: Any = None
        self._lock = threading.Lock()

    @property
    def model_info(self) -> dict[str, Any]:
        return {"name": "stub", "variant": "stub", "scca": "none", "z_mode": "sizp", "input_size": 0,
                "num_objects": len(self.objects), "obj_ids": list(self.objects.ids), "weights_sha256": "0" * 64,
                "device": "cpu", "precision": "fp32"}

    def warmup(self, batch_sizes: Sequence[int] = (1,)) -> None:
        if self.warmup_gate is not None:
            self.warmup_gate.wait()

    def prepare(self, image: np.ndarray, cam_K: Any, detections: Sequence[Any], views: int | None = None,
                box_fit: bool | None = None) -> tuple[list[Any], list[Any]]:
        self.last_options = {"views": views, "box_fit": box_fit}
        K = np.asarray(cam_K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InvalidInputError("invalid_intrinsics", "stub: bad K")
        rois, rejected = [], []
        H, W = image.shape[:2]
        for i, d in enumerate(detections):
            x, y, w, h = d.bbox
            if not (w > 0 and h > 0):
                raise InvalidInputError("invalid_box", f"detection {i}: stub: bad box")
            if d.obj_id not in self.objects:
                rejected.append(Rejection(i, d.obj_id, "unknown_object"))
            elif x >= W or y >= H or x + w <= 0 or y + h <= 0:
                rejected.append(Rejection(i, d.obj_id, "box_outside_image"))
            else:
                rois.append(StubRoI(i, d.obj_id, self.objects.index(d.obj_id), tuple(d.bbox)))
        return rois, rejected

    def predict(self, rois: Sequence[Any]) -> list[PoseEstimate]:
        with self._lock:
            self.batches.append(len(rois))
            self.seen.extend(rois)
            n = len(self.batches)
        if self.gate is not None:
            self.gate.wait()
        if self.hang_s:
            time.sleep(self.hang_s)
        if self.fail_every and n % self.fail_every == 0:
            raise RuntimeError(f"stub failure in batch {n}")
        time.sleep(self.service_time_s + self.per_roi_s * len(rois))
        out = []
        for r in rois:
            x, y, w, _ = getattr(r, "bbox", (0.0, 0.0, 1.0, 1.0))
            conf = self.confidences.get(r.obj_id, self.confidence)
            out.append(PoseEstimate(
                detection=r.detection, obj_id=r.obj_id, detected_obj_id=r.obj_id, confidence=conf,
                detected_confidence=conf, R=np.eye(3), t=np.array([x, y, 1000.0 + w]),
                quaternion=np.array([1.0, 0.0, 0.0, 0.0])))
        return out
