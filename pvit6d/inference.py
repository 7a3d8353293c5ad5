"""PoseEstimator: (image, K, detections) -> 6D poses with confidences. The one entry the service uses.

Two steps, so a server can batch RoIs of many requests into one forward pass:
  prepare(image, cam_K, detections) -> RoIInputs (one per usable detection) + Rejections
  predict(rois)                      -> PoseEstimates, one per RoI, same order
`estimate` does both for one image. With test-time crop views (geometry/crop_views.py; one view by
default) each RoI holds several crops of its detection, and `predict` combines their poses into one.
`predict` ends with the box fit (geometry/box_fit.py) for the RoIs prepared with it (on unless the
estimator is made with box_fit=None; `prepare` may choose otherwise per request, as it may the views):
the translation is moved toward the one that makes the projected object fit its detection box, which
helps with tight boxes (the default evaluation's visible boxes) and less, or not at all, with loose
ones. On CUDA the image is uploaded once and all its RoIs are cropped
on the GPU; on the CPU each RoI is cropped with cv2.warpAffine. Both follow geometry/roi.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pvit6d.calibration import CalibrationSet
from pvit6d.device import resolve_device, resolve_dtype
from pvit6d.geometry.allocentric import allocentric_to_egocentric, egocentric_to_allocentric
from pvit6d.geometry.box_fit import DEFAULT_BOX_FIT, BoxFit, fit_translation_to_box
from pvit6d.geometry.camera import InvalidIntrinsicsError, check_intrinsics
from pvit6d.geometry.crop_views import (
    SINGLE_VIEW,
    VIEW_COUNTS,
    CropViews,
    combine_view_poses,
    turn_crop_affine,
    undo_crop_turn,
    view_boxes,
)
from pvit6d.geometry.roi import (
    InvalidBoxError,
    bbox_overlaps_image,
    check_bbox,
    crop_affine,
    crop_image,
    crop_images_torch,
    roi_from_bbox,
    sizp_focal,
)
from pvit6d.geometry.rotation import matrix_to_quaternion
from pvit6d.models.checkpoint import Checkpoint, load_checkpoint
from pvit6d.models.cnn_stem import CnnPatchEmbed
from pvit6d.models.decode import CropGeometry, decode_poses
from pvit6d.objects import ObjectRegistry

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "default"


class InvalidInputError(ValueError):
    """A request the estimator cannot use; `code` is stable and machine-readable."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Detection:
    """One 2D detection of the upstream detector."""

    obj_id: int
    bbox: tuple[float, float, float, float]  # x, y, w, h in pixels
    score: float | None = None


@dataclass(frozen=True)
class Rejection:
    """A detection that produced no pose; reason in {"unknown_object", "box_outside_image"}."""

    detection: int  # index into the request's detections
    obj_id: int
    reason: str


@dataclass(frozen=True)
class RoIInput:
    """One prepared detection, ready to be batched with others (of any image) into `predict`: its crops,
    one per test-time view (V views as chosen in `prepare`, 1 by default; view 0 is the box itself)."""

    detection: int
    obj_id: int
    obj_index: int  # class index of obj_id in the model
    crops: torch.Tensor  # (V, 3, S, S) normalised, float32, on the estimator's device
    cam_K: np.ndarray  # (3, 3) float64, intrinsics of the full image
    centers: tuple[tuple[float, float], ...]  # V RoI centres, px
    sides: tuple[float, ...]  # V RoI sides, px
    focals: tuple[float, ...]  # V SIZP focal lengths, px
    angles: tuple[float, ...]  # V in-plane turns of the crops, radians (geometry/crop_views.py)
    bbox: tuple[float, float, float, float]  # the detection box x, y, w, h, px
    image_size: tuple[int, int]  # width, height of the full image, px
    box_fit: bool = False  # end with the box fit (the estimator's parameters)


@dataclass(frozen=True)
class PoseEstimate:
    """The pose of one detection. R, t map model to camera coordinates (t in mm)."""

    detection: int
    obj_id: int  # refined class: argmax of the confidence head
    detected_obj_id: int  # the class the detector gave (and the pose tokens used)
    confidence: float  # sigmoid score of the refined class, in [0, 1]
    detected_confidence: float  # sigmoid score of the detected class
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) mm
    quaternion: np.ndarray  # (4,) w, x, y, z


class PoseEstimator:
    """Runs a PViT-6D checkpoint. Not thread-safe: give it one worker thread (the service's engine)."""

    def __init__(
        self, checkpoint: Checkpoint, device: str = "auto", precision: str = "auto",
        box_fit: BoxFit | None = DEFAULT_BOX_FIT, views: CropViews = SINGLE_VIEW,
    ) -> None:
        self.checkpoint = checkpoint
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(self.device, precision)
        self.objects = ObjectRegistry.from_metadata(checkpoint.objects)
        pre = checkpoint.preprocessing
        self.input_size = pre.input_size
        self.roi_scale = pre.roi_scale
        cfg = checkpoint.config
        self.model = checkpoint.model.to(device=self.device, dtype=self.dtype).eval()
        if isinstance(self.model.backbone.patch_embed, CnnPatchEmbed):
            self.model.backbone.patch_embed.fuse_batchnorms()  # the same function, 1.9x faster
        self._mean = torch.tensor(pre.mean, device=self.device).view(3, 1, 1) * 255.0
        self._std = torch.tensor(pre.std, device=self.device).view(3, 1, 1) * 255.0
        self._diameters = torch.tensor([o.diameter for o in self.objects], dtype=torch.float64)
        self.box_fit = box_fit  # the default; a request may turn it on (these parameters, else the defaults)
        self._box_fit_params = box_fit or DEFAULT_BOX_FIT
        no_hull = np.zeros((0, 3))
        self._hull, self._hull_valid = _padded(  # the box fit leaves objects saved without hull points alone
            [no_hull if o.hull_points is None else o.hull_points for o in self.objects], np.zeros(3))
        self.views = views
        self._sym_R, _ = _padded([o.sym_R for o in self.objects], np.eye(3))  # identity first, then identities
        self._sym_t, _ = _padded([o.sym_t for o in self.objects], np.zeros(3))
        self._z_mode = cfg.z_mode
        self._allocentric = cfg.allocentric

    @classmethod
    def from_checkpoint(
        cls, path: str | Path | None = None, device: str = "auto", precision: str = "auto",
        box_fit: BoxFit | None = DEFAULT_BOX_FIT, views: CropViews = SINGLE_VIEW,
    ) -> PoseEstimator:
        """Load a checkpoint folder; None means the bundled default model. box_fit None: no box fit."""
        if path is None:
            path = DEFAULT_CHECKPOINT
            if not (path / "model.json").is_file():
                raise FileNotFoundError(f"no model yet: the bundled default model is missing at {path}")
        return cls(load_checkpoint(path), device=device, precision=precision, box_fit=box_fit, views=views)

    @property
    def model_info(self) -> dict[str, Any]:
        """What is loaded, for /v1/model and metrics labels."""
        cfg = self.checkpoint.config
        return {
            "name": self.checkpoint.sidecar.get("name", self.checkpoint.path.name),
            "variant": cfg.variant,
            "scca": cfg.scca,
            "z_mode": cfg.z_mode,
            "input_size": self.input_size,
            "num_objects": cfg.num_objects,
            "obj_ids": list(self.objects.ids),
            "weights_sha256": self.checkpoint.sidecar["weights"]["sha256"],
            "device": str(self.device),
            "precision": "bf16" if self.dtype == torch.bfloat16 else "fp32",
            "box_fit": None if self.box_fit is None else {
                "weight": self.box_fit.weight, "aspect_tolerance": self.box_fit.aspect_tolerance,
                "objects_without_hull": [o.obj_id for o in self.objects if o.hull_points is None],
            },
            "views": asdict(self.views),
            "calibration": None if self.calibration is None else {
                "precisions": list(self.calibration.precisions),
                "default_precision": self.calibration.default_precision,
            },
        }

    @property
    def calibration(self) -> CalibrationSet | None:
        """The checkpoint's per-object confidence thresholds (pvit6d/calibration.py), if it carries them."""
        return self.checkpoint.calibration

    # -- prepare -----------------------------------------------------------------------------
    def prepare(
        self, image: np.ndarray, cam_K: Any, detections: Sequence[Detection],
        views: int | None = None, box_fit: bool | None = None,
    ) -> tuple[list[RoIInput], list[Rejection]]:
        """Validate and crop. image: (H, W, 3) uint8 RGB; cam_K (3, 3) px. views (crops per detection, one
        of VIEW_COUNTS) and box_fit (on or off) override the estimator's defaults for these RoIs.

        Raises InvalidInputError (codes: invalid_image, invalid_intrinsics, invalid_box, invalid_views)
        for problems that make the whole request unusable; unknown objects and boxes outside the image
        come back as Rejections so the other detections still get poses.
        """
        if views is None:
            crop_views = self.views
        else:
            try:
                crop_views = replace(self.views, count=views)
            except ValueError as exc:
                raise InvalidInputError("invalid_views", str(exc)) from exc
        fit = self.box_fit is not None if box_fit is None else bool(box_fit)
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise InvalidInputError(
                "invalid_image",
                f"image must be an (H, W, 3) uint8 RGB array, got {getattr(image, 'dtype', type(image))} "
                f"{getattr(image, 'shape', '')}",
            )
        H, W = image.shape[:2]
        if H < 1 or W < 1:
            raise InvalidInputError("invalid_image", f"image is empty ({W}x{H})")
        try:
            K = check_intrinsics(cam_K)
        except InvalidIntrinsicsError as exc:
            raise InvalidInputError("invalid_intrinsics", str(exc)) from exc

        accepted: list[tuple[int, Detection, np.ndarray]] = []
        rejected: list[Rejection] = []
        for i, det in enumerate(detections):
            try:
                bbox = check_bbox(det.bbox)
            except InvalidBoxError as exc:
                raise InvalidInputError("invalid_box", f"detection {i}: {exc}") from exc
            if det.obj_id not in self.objects:
                rejected.append(Rejection(i, det.obj_id, "unknown_object"))
            elif not bbox_overlaps_image(bbox, W, H):
                rejected.append(Rejection(i, det.obj_id, "box_outside_image"))
            else:
                accepted.append((i, det, bbox))
        if not accepted:
            return [], rejected

        S, V = self.input_size, crop_views.count
        geo = []  # (centre, side, focal, affine, turn) per view of each accepted detection, detection-major
        size = (int(W), int(H))
        for _, _, bbox in accepted:
            for box, turn in zip(*view_boxes(bbox, crop_views), strict=True):
                center, side = roi_from_bbox(box, self.roi_scale)
                A = crop_affine(center, side, S)
                geo.append(((float(center[0]), float(center[1])), float(side), float(sizp_focal(K, box[2:])),
                            turn_crop_affine(A, turn, S) if turn else A, float(turn)))
        if self.device.type == "cuda":
            img = torch.from_numpy(image).to(self.device, non_blocking=True).permute(2, 0, 1).float()
            A = torch.from_numpy(np.stack([g[3] for g in geo]))
            crops = crop_images_torch(img, A, S)
        else:
            crops = torch.from_numpy(np.stack([crop_image(image, g[3], S) for g in geo])).permute(0, 3, 1, 2).float()
        crops = (crops - self._mean) / self._std
        rois = []
        for k, (i, det, bbox) in enumerate(accepted):
            own = geo[k * V:(k + 1) * V]
            rois.append(RoIInput(
                detection=i,
                obj_id=det.obj_id,
                obj_index=self.objects.index(det.obj_id),
                crops=crops[k * V:(k + 1) * V],
                cam_K=K,
                centers=tuple(g[0] for g in own),
                sides=tuple(g[1] for g in own),
                focals=tuple(g[2] for g in own),
                angles=tuple(g[4] for g in own),
                bbox=(float(bbox[0]), float(bbox[1]), float(bbox[2]), float(bbox[3])),
                image_size=size,
                box_fit=fit,
            ))
        return rois, rejected

    # -- predict -----------------------------------------------------------------------------
    @torch.inference_mode()
    def predict(self, rois: Sequence[RoIInput]) -> list[PoseEstimate]:
        """One forward pass over RoIs of any number of images (all their view crops); results in input order.
        The poses of a RoI's views are combined and its scores are their mean; then RoIs prepared with
        the box fit are fitted to their boxes."""
        if not rois:
            return []
        counts = torch.tensor([r.crops.shape[0] for r in rois])
        images = torch.cat([r.crops for r in rois]).to(self.device, self.dtype)
        obj_index = torch.tensor([r.obj_index for r in rois], dtype=torch.int64)
        out = self.model(images, obj_index.repeat_interleave(counts).to(self.device))
        cam_K = torch.from_numpy(np.stack([r.cam_K for r in rois]))
        geometry = CropGeometry(
            cam_K=cam_K.repeat_interleave(counts, dim=0),
            center=torch.tensor([c for r in rois for c in r.centers], dtype=torch.float64),
            side=torch.tensor([s for r in rois for s in r.sides], dtype=torch.float64),
            focal=torch.tensor([f for r in rois for f in r.focals], dtype=torch.float64),
            diameter=self._diameters[obj_index].repeat_interleave(counts),
        )
        rot6d, gamma = out.rot6d.float().cpu(), out.gamma.float().cpu()
        angles = torch.tensor([a for r in rois for a in r.angles], dtype=torch.float64)
        if angles.any():
            rot6d, gamma = undo_crop_turn(rot6d, gamma, angles, self._roll_axes(geometry))
        R, t = decode_poses(rot6d, gamma, geometry, self.input_size, self._z_mode, self._allocentric)
        R, t, scores = self._combine_views(R, t, torch.sigmoid(out.conf_logits.float()).cpu(), counts, obj_index)
        fit = torch.tensor([r.box_fit for r in rois]).nonzero()[:, 0]
        if len(fit):  # the whole box, where the network has the amodal head, from each RoI's first (plain) view
            amodal = None if out.amodal is None else out.amodal.float().cpu()[(torch.cumsum(counts, 0) - counts)[fit]]
            R[fit], t[fit] = self._fit_to_boxes(R[fit], t[fit], cam_K[fit], [rois[k] for k in fit], obj_index[fit],
                                                amodal)
        q = matrix_to_quaternion(R)
        best = scores.argmax(dim=1)
        results = []
        for k, roi in enumerate(rois):
            b = int(best[k])
            results.append(
                PoseEstimate(
                    detection=roi.detection,
                    obj_id=self.objects.obj_id(b),
                    detected_obj_id=roi.obj_id,
                    confidence=float(scores[k, b]),
                    detected_confidence=float(scores[k, roi.obj_index]),
                    R=R[k].numpy(),
                    t=t[k].numpy(),
                    quaternion=q[k].numpy(),
                )
            )
        return results

    def _roll_axes(self, geometry: CropGeometry) -> torch.Tensor:
        """(N, 3) the axes a turned crop rolls the predicted rotation about: the z axis of an allocentric
        rotation, else the viewing ray through the RoI centre."""
        if self._allocentric:
            return torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(len(geometry.center), 3)
        ones = torch.ones_like(geometry.side)[:, None]
        rays = torch.linalg.solve(geometry.cam_K.double(), torch.cat([geometry.center, ones], 1)[..., None])[..., 0]
        return rays / rays.norm(dim=1, keepdim=True)

    def _combine_views(
        self, R: torch.Tensor, t: torch.Tensor, scores: torch.Tensor, counts: torch.Tensor, obj_index: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per RoI, its views' R (N, 3, 3), t (N, 3) and scores (N, C), N = counts.sum(), combined into
        (B, 3, 3), (B, 3), (B, C), B = len(counts); RoIs with the same view count go together."""
        B = len(counts)
        starts = torch.cumsum(counts, 0) - counts
        R_out, t_out = R.new_empty((B, 3, 3)), t.new_empty((B, 3))
        s_out = scores.new_empty((B, scores.shape[1]))
        for V in counts.unique().tolist():
            ks = (counts == V).nonzero()[:, 0]
            rows = starts[ks, None] + torch.arange(V)  # (n, V) rows of R, t, scores
            if V == 1:
                R_out[ks], t_out[ks] = R[rows[:, 0]], t[rows[:, 0]]
            else:
                cls = obj_index[ks]
                R_out[ks], t_out[ks] = combine_view_poses(R[rows], t[rows], self._sym_R[cls], self._sym_t[cls])
            s_out[ks] = scores[rows].mean(dim=1)
        return R_out, t_out, s_out

    def _fit_to_boxes(
        self, R: torch.Tensor, t: torch.Tensor, cam_K: torch.Tensor, rois: Sequence[RoIInput],
        obj_index: torch.Tensor, amodal: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The box fit of R (B, 3, 3), t (B, 3) mm with the RoIs' cam_K (B, 3, 3), class indices (B,) and, from
        a network with the amodal head, the predicted extensions to the whole box (B, 4), on the CPU; an
        allocentric rotation turns with the new t."""
        t_fit = fit_translation_to_box(
            R, t,
            cam_K=cam_K,
            bbox=torch.tensor([r.bbox for r in rois], dtype=torch.float64),
            image_size=torch.tensor([r.image_size for r in rois], dtype=torch.float64),
            points=self._hull[obj_index],
            valid=self._hull_valid[obj_index],
            fit=self._box_fit_params,
            amodal=amodal,
        )
        if self._allocentric:  # the network saw the object's appearance, which moves with its ray
            R = allocentric_to_egocentric(egocentric_to_allocentric(R, t), t_fit)
        return R, t_fit

    def estimate(
        self, image: np.ndarray, cam_K: Any, detections: Sequence[Detection],
        views: int | None = None, box_fit: bool | None = None,
    ) -> tuple[list[PoseEstimate], list[Rejection]]:
        """prepare + predict for one image."""
        rois, rejected = self.prepare(image, cam_K, detections, views=views, box_fit=box_fit)
        return self.predict(rois), rejected

    def warmup(self, batch_sizes: Sequence[int] = (1, 8)) -> None:
        """Run dummy batches so the first real request pays no start-up cost (allocations, kernels): per
        size n one batch of n crops (rounded up to whole RoIs at the default views), then one RoI at each
        other view count, so that a request choosing its views pays none either."""
        image = np.zeros((64, 64, 3), np.uint8)
        K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
        det = Detection(self.objects.ids[0], (16.0, 16.0, 32.0, 32.0))
        rois, _ = self.prepare(image, K, [det])
        for n in batch_sizes:
            self.predict(rois * -(-n // self.views.count))
        for count in VIEW_COUNTS:
            if count != self.views.count:
                self.predict(self.prepare(image, K, [det], views=count)[0])


def _padded(per_class: Sequence[np.ndarray], fill: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Per class, its (n_c, *item) array padded with `fill` (item-shaped) to one length N = max(1, n_c):
    a (C, N, *item) float64 tensor and a (C, N) mask of the real entries."""
    n = max(1, max(len(a) for a in per_class))
    out = torch.tensor(np.asarray(fill, np.float64)).repeat(len(per_class), n, *([1] * np.ndim(fill)))
    valid = torch.zeros((len(per_class), n), dtype=torch.bool)
    for c, a in enumerate(per_class):
        out[c, : len(a)] = torch.tensor(np.asarray(a, np.float64))
        valid[c, : len(a)] = True
    return out, valid
