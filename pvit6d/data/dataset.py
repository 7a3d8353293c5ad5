"""RoI training samples from BOP scenes (torch Dataset).

Each sample is one annotated object instance: its visible box (cut back where an edge occluder is
pasted over the object, then jittered) is turned into a square crop exactly as at inference
(geometry/roi.py), colour-augmented, and paired with its targets: the allocentric rotation, the
translation codes (SITP offsets + depth code) and the crop geometry needed to decode predictions.
A fraction of samples are denoising false positives (the paper's
trick for a meaningful confidence): the crop is given a wrong class, or shows background with no
object; their target confidence is 0 and they carry no pose loss.

Deterministic: sample `i` of epoch `e` draws all its randomness from default_rng([seed, e, i]), so
results do not depend on the number of loader workers and resume is exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from pvit6d.data.augment import (
    AugmentConfig,
    coarse_dropout,
    color_augment,
    downscale,
    jitter_box,
    occlude_box_edge,
    paste_occluders,
)
from pvit6d.data.bop import BopScene, load_scene, scene_ids
from pvit6d.geometry.allocentric import egocentric_to_allocentric
from pvit6d.geometry.roi import crop_affine, crop_image, roi_from_bbox, sizp_focal
from pvit6d.geometry.translation import encode_translation
from pvit6d.objects import ObjectRegistry
from pvit6d.pixel_norm import IMAGENET_MEAN, IMAGENET_STD

BACKGROUND = -1  # target class of a background (object removed) sample


@dataclass(frozen=True)
class SampleConfig:
    input_size: int = 224
    roi_scale: float = 1.2
    z_mode: str = "sizp"
    allocentric: bool = True
    min_visib_fract: float = 0.1
    min_box_px: float = 6.0
    fp_wrong_class: float = 0.1  # probability of a wrong-class false positive
    fp_background: float = 0.05  # probability of a background (no object) false positive
    augment: bool = True
    aug: AugmentConfig = field(default_factory=AugmentConfig)
    mean: tuple[float, float, float] = IMAGENET_MEAN  # input normalisation (RGB, on [0, 1] pixels): the model's
    std: tuple[float, float, float] = IMAGENET_STD


@dataclass(frozen=True)
class _Instance:
    split: int
    scene_id: int
    im_id: int
    gt_index: int
    obj_id: int


class RoiDataset(Dataset):
    """RoI samples of every instance (visible enough, of a known object) in the given BOP splits."""

    def __init__(
        self,
        split_dirs: Sequence[str | Path],
        objects: ObjectRegistry,
        config: SampleConfig,
        seed: int = 0,
        image_filter: Any = None,
    ) -> None:
        """split_dirs: BOP split folders (e.g. DATASET/train_pbr); image_filter(split, scene, im) -> bool."""
        if not split_dirs:
            raise ValueError("RoiDataset needs at least one BOP split folder")
        self.objects = objects
        self.config = config
        self.seed = seed
        self.epoch = 0
        self.scenes: dict[tuple[int, int], BopScene] = {}
        self.rgb_paths: dict[tuple[int, int, int], Path] = {}
        instances: list[_Instance] = []
        for k, split_dir in enumerate(split_dirs):
            ids = scene_ids(split_dir)
            if not ids:
                raise FileNotFoundError(f"no scene folders in BOP split {split_dir}")
            for sid in ids:
                scene = load_scene(split_dir, sid)
                self.scenes[(k, sid)] = scene
                rgb_files = _index_images(scene.path)
                for im_id in scene.image_ids:
                    if image_filter is not None and not image_filter(k, sid, im_id):
                        continue
                    stem = f"{im_id:06d}"
                    if stem not in rgb_files:
                        raise FileNotFoundError(
                            f"image missing: {scene.path / 'rgb' / stem}.(png|jpg), listed in scene_camera.json"
                        )
                    self.rgb_paths[(k, sid, im_id)] = rgb_files[stem]
                    for g, (gt, info) in enumerate(zip(scene.gt[im_id], scene.gt_info[im_id], strict=True)):
                        if gt.obj_id not in objects:
                            continue
                        w, h = info.bbox_visib[2:]
                        if info.visib_fract < config.min_visib_fract or min(w, h) < config.min_box_px:
                            continue
                        instances.append(_Instance(k, sid, im_id, g, gt.obj_id))
        if not instances:
            raise ValueError(f"no usable object instances in {list(map(str, split_dirs))} for objects {objects.ids}")
        self.instances = instances
        self._mean = np.array(config.mean, np.float32) * 255
        self._std = np.array(config.std, np.float32) * 255

    def __len__(self) -> int:
        return len(self.instances)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __getitem__(self, index: int) -> dict[str, Any]:
        cfg = self.config
        rng = np.random.default_rng([self.seed, self.epoch, index])
        inst = self.instances[index]
        scene = self.scenes[(inst.split, inst.scene_id)]
        gt = scene.gt[inst.im_id][inst.gt_index]
        info = scene.gt_info[inst.im_id][inst.gt_index]
        K = scene.cameras[inst.im_id].K
        path = self.rgb_paths[(inst.split, inst.scene_id, inst.im_id)]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise OSError(f"cannot read image {path}")
        H, W = image.shape[:2]
        true_index = self.objects.index(inst.obj_id)
        obj_index, target_index, bbox = true_index, true_index, np.asarray(info.bbox_visib, np.float64)
        # of the object's silhouette; an edge occluder's cut lowers it (occluders pasted into the crop do not count)
        visib_fract = float(info.visib_fract)
        kind = rng.random() if cfg.augment else 1.0
        if kind < cfg.fp_background:
            box = _background_box(scene, inst.im_id, bbox, W, H, rng)
            if box is not None:
                bbox, target_index = box, BACKGROUND
                obj_index = int(rng.integers(len(self.objects)))
        elif kind < cfg.fp_background + cfg.fp_wrong_class and len(self.objects) > 1:
            obj_index = int((true_index + rng.integers(1, len(self.objects))) % len(self.objects))
        if cfg.augment and cfg.aug.edge_occluder_prob > 0 and target_index != BACKGROUND:
            others = [i.bbox_visib for g, i in enumerate(scene.gt_info[inst.im_id])
                      if g != inst.gt_index and i.visib_fract >= cfg.min_visib_fract and min(i.bbox_visib[2:]) >= 8]
            before = bbox
            image, bbox = occlude_box_edge(image, bbox, np.asarray(others, np.float64), cfg.aug, rng)
            visib_fract *= float(bbox[2] * bbox[3] / max(before[2] * before[3], 1e-9))
        amodal = amodal_extension(bbox, info.bbox_obj, W, H)
        if cfg.augment:
            bbox = jitter_box(bbox, cfg.aug, rng)
        center, side = roi_from_bbox(bbox, cfg.roi_scale)
        A = crop_affine(center, side, cfg.input_size)
        crop = cv2.cvtColor(crop_image(image, A, cfg.input_size), cv2.COLOR_BGR2RGB)
        if cfg.augment:
            crop = paste_occluders(crop, image[..., ::-1], cfg.aug, rng)
            crop = coarse_dropout(color_augment(downscale(crop, cfg.aug, rng), cfg.aug, rng), cfg.aug, rng)
        tensor = torch.from_numpy(((crop.astype(np.float32) - self._mean) / self._std).transpose(2, 0, 1).copy())

        diameter = self.objects[inst.obj_id].diameter
        focal = float(sizp_focal(K, bbox[2:]))
        R = torch.from_numpy(gt.R)
        t = torch.from_numpy(gt.t)
        R_target = egocentric_to_allocentric(R, t) if cfg.allocentric else R
        gamma = encode_translation(gt.t, K, center, side, focal, diameter, cfg.input_size, cfg.z_mode)
        positive = target_index == true_index and obj_index == true_index
        return {
            "image": tensor,
            "obj_index": torch.tensor(obj_index, dtype=torch.int64),
            "target_index": torch.tensor(target_index if target_index == BACKGROUND else true_index),
            "positive": torch.tensor(positive),
            "R_target": R_target.float(),
            "R": R.float(),
            "t": t,
            "gamma": torch.from_numpy(gamma).float(),
            "cam_K": torch.from_numpy(K),
            "center": torch.from_numpy(np.asarray(center, np.float64)),
            "side": torch.tensor(float(side), dtype=torch.float64),
            "focal": torch.tensor(focal, dtype=torch.float64),
            "diameter": torch.tensor(diameter, dtype=torch.float64),
            "visib_fract": torch.tensor(visib_fract, dtype=torch.float32),
            "amodal": torch.from_numpy(amodal).float(),
            "key": torch.tensor([inst.split, inst.scene_id, inst.im_id, inst.gt_index]),
        }


AMODAL_MAX = 3.0
"""Cap of the amodal target per side, in visible box sides (an object 10 % visible along an axis reaches 9)."""


def amodal_extension(bbox_visib: np.ndarray, bbox_obj: np.ndarray, W: int, H: int) -> np.ndarray:
    """(4,) per side (left, top, right, bottom) how far the object's whole box, cut to the W x H image, reaches
    past its visible box, in units of the visible box's width (left, right) or height (top, bottom); 0 where it
    does not (or the boxes are missing), at most AMODAL_MAX. Boxes x, y, w, h px."""
    x, y, w, h = (float(v) for v in bbox_visib)
    ox, oy, ow, oh = (float(v) for v in bbox_obj)
    if w <= 0 or h <= 0 or ow <= 0 or oh <= 0:
        return np.zeros(4)
    lo = np.array([max(ox, 0.0), max(oy, 0.0)])
    hi = np.array([min(ox + ow, float(W)), min(oy + oh, float(H))])
    size = np.array([w, h])
    before = (np.array([x, y]) - lo) / size
    after = (hi - np.array([x + w, y + h])) / size
    return np.clip(np.concatenate([before, after]), 0.0, AMODAL_MAX)


def _index_images(scene_path: Path) -> dict[str, Path]:
    """rgb/ (or gray/) files of a scene by stem."""
    for folder in ("rgb", "gray"):
        d = scene_path / folder
        if d.is_dir():
            return {p.stem: p for p in d.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg")}
    raise FileNotFoundError(f"no rgb/ folder in scene {scene_path}")


def _background_box(
    scene: BopScene, im_id: int, like: np.ndarray, W: int, H: int, rng: np.random.Generator
) -> np.ndarray | None:
    """A box of the size of `like` placed where it overlaps no annotated object (IoU < 0.05)."""
    w, h = like[2:]
    if w >= W or h >= H:
        return None
    boxes = np.array([info.bbox_visib for info in scene.gt_info[im_id]], np.float64).reshape(-1, 4)
    for _ in range(10):
        box = np.array([rng.uniform(0, W - w), rng.uniform(0, H - h), w, h])
        if _max_iou(box, boxes) < 0.05:
            return box
    return None


def _max_iou(box: np.ndarray, boxes: np.ndarray) -> float:
    x0 = np.maximum(box[0], boxes[:, 0])
    y0 = np.maximum(box[1], boxes[:, 1])
    x1 = np.minimum(box[0] + box[2], boxes[:, 0] + boxes[:, 2])
    y1 = np.minimum(box[1] + box[3], boxes[:, 1] + boxes[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    union = box[2] * box[3] + boxes[:, 2] * boxes[:, 3] - inter
    return float((inter / np.maximum(union, 1e-9)).max()) if len(boxes) else 0.0
