"""Training augmentations: detector-box jitter, and colour, sharpness, resolution and occlusion changes on crops
(numpy, cv2).

Every function takes an explicit numpy Generator so a sample's augmentation depends only on its
seed (deterministic across worker counts and on resume).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Defaults follow the paper's recipe (box: uniform scale 10 %, shift 35 %). The fields from `gamma` on default
    to off, so that a run configured before they existed draws the same augmentations."""

    box_scale: float = 0.10  # box w, h scaled by U(1 - box_scale, 1 + box_scale)
    box_shift: float = 0.35  # box centre shifted by U(-box_shift, box_shift) * (w, h)
    color_prob: float = 0.8
    brightness: float = 0.3  # multiplicative, U(1 - b, 1 + b)
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.03  # fraction of the hue circle
    channel_gain: float = 0.1  # per-channel colour jitter
    blur_prob: float = 0.2
    noise_prob: float = 0.3
    noise_std: float = 8.0  # grey levels
    dropout_prob: float = 0.5  # coarse dropout: a few rectangles filled with noise
    dropout_max_holes: int = 4
    dropout_max_frac: float = 0.3  # of the crop side
    gamma: float = 0.0  # std of log(gamma) of a tone curve 255 * (x / 255) ** gamma, within the colour step
    sharpen_prob: float = 0.0  # unsharp mask, amount U(0.3, 1.5), sigma U(0.5, 1.5) px
    downscale_prob: float = 0.0  # the crop resized down to U(downscale_min, 1) of its side and back up
    downscale_min: float = 0.5
    occluder_prob: float = 0.0  # 1-2 patches cut from elsewhere in the same image pasted over the crop
    occluder_max_frac: float = 0.5  # of the crop side
    edge_occluder_prob: float = 0.0  # an occluder pressed against one side of the object, its box cut to match
    edge_occluder_max_cut: float = 0.55  # of the box's extent along the cut axis

    def __post_init__(self) -> None:
        for name in ("sharpen_prob", "downscale_prob", "occluder_prob", "edge_occluder_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"augment.{name} is {getattr(self, name)}: a probability in [0, 1] was expected")
        if self.gamma < 0:
            raise ValueError(f"augment.gamma is {self.gamma}: a standard deviation >= 0 was expected")
        if not 0.0 < self.downscale_min <= 1.0 or not 0.15 <= self.occluder_max_frac <= 1.0:
            raise ValueError(
                f"augment.downscale_min is {self.downscale_min}, augment.occluder_max_frac {self.occluder_max_frac}: "
                "fractions of the crop side in (0, 1] and [0.15, 1] were expected"
            )
        if not 0.15 <= self.edge_occluder_max_cut <= 0.8:
            raise ValueError(
                f"augment.edge_occluder_max_cut is {self.edge_occluder_max_cut}: a fraction of the box in [0.15, 0.8] "
                "was expected"
            )


def jitter_box(bbox: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """(x, y, w, h) -> a box of the same object as a sloppy detector would give it."""
    x, y, w, h = bbox
    cx, cy = x + w / 2, y + h / 2
    scale = rng.uniform(1 - cfg.box_scale, 1 + cfg.box_scale)
    cx += rng.uniform(-cfg.box_shift, cfg.box_shift) * w
    cy += rng.uniform(-cfg.box_shift, cfg.box_shift) * h
    w, h = w * scale, h * scale
    return np.array([cx - w / 2, cy - h / 2, w, h])


def color_augment(crop: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation, per-channel gain, gamma, hue; blur or sharpening; noise: RGB uint8 crop
    (S, S, 3) -> the same shape and dtype."""
    img = crop.astype(np.float32)
    if rng.random() < cfg.color_prob:
        img *= rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
        mean = img.mean()
        img = (img - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + mean
        grey = img.mean(axis=2, keepdims=True)
        img = (img - grey) * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation) + grey
        img *= rng.uniform(1 - cfg.channel_gain, 1 + cfg.channel_gain, size=3).astype(np.float32)
        img = np.clip(img, 0, 255)
        if cfg.gamma > 0:
            img = 255.0 * (img / 255.0) ** np.float32(np.exp(rng.normal(0.0, cfg.gamma)))
        if cfg.hue > 0:
            hsv = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2HSV)
            shift = round(rng.uniform(-cfg.hue, cfg.hue) * 180)
            hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).astype(np.float32)
    if rng.random() < cfg.blur_prob:
        k = int(rng.choice([3, 5]))
        img = cv2.GaussianBlur(img, (k, k), 0)
    if cfg.sharpen_prob > 0 and rng.random() < cfg.sharpen_prob:
        blurred = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.5))
        img = img + np.float32(rng.uniform(0.3, 1.5)) * (img - blurred)
    if rng.random() < cfg.noise_prob:
        img += rng.normal(0, cfg.noise_std * rng.uniform(0.2, 1.0), img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def coarse_dropout(crop: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Fill up to `dropout_max_holes` random rectangles with noise (simulated occluders)."""
    if rng.random() >= cfg.dropout_prob:
        return crop
    out = crop.copy()
    S = crop.shape[0]
    for _ in range(int(rng.integers(1, cfg.dropout_max_holes + 1))):
        hw = rng.uniform(0.05, cfg.dropout_max_frac, size=2) * S
        x0, y0 = rng.uniform(0, S - hw[0]), rng.uniform(0, S - hw[1])
        xs, ys = slice(int(x0), int(x0 + hw[0]) + 1), slice(int(y0), int(y0 + hw[1]) + 1)
        patch = out[ys, xs]
        patch[:] = rng.integers(0, 256, size=3, dtype=np.uint8) if rng.random() < 0.5 else rng.integers(
            0, 256, size=patch.shape, dtype=np.uint8
        )
    return out


def downscale(crop: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """The crop (S, S, 3) at a lower resolution, U(downscale_min, 1) of S, resized back to S: the detail of an
    object seen smaller or through a softer lens than the renderer's."""
    if cfg.downscale_prob <= 0 or rng.random() >= cfg.downscale_prob:  # off: no draw, earlier runs unchanged
        return crop
    S = crop.shape[0]
    small = max(4, round(S * rng.uniform(cfg.downscale_min, 1.0)))
    shrunk = cv2.resize(crop, (small, small), interpolation=cv2.INTER_AREA)
    return cv2.resize(shrunk, (S, S), interpolation=cv2.INTER_LINEAR)


def paste_occluders(crop: np.ndarray, image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Cover parts of the crop (S, S, 3) with 1-2 rectangular or elliptical patches cut from random places of the
    full image (H, W, 3, the same colour order): occluders with the textures and objects of a scene, where
    `coarse_dropout` gives flat colour or noise."""
    if cfg.occluder_prob <= 0 or rng.random() >= cfg.occluder_prob:  # off: no draw, earlier runs unchanged
        return crop
    out = crop.copy()
    S = crop.shape[0]
    H, W = image.shape[:2]
    for _ in range(int(rng.integers(1, 3))):
        pw, ph = (rng.uniform(0.15, cfg.occluder_max_frac, size=2) * S).astype(int).clip(1, S)
        sw, sh = (np.array([pw, ph]) * rng.uniform(0.5, 2.0)).astype(int).clip(2, [W, H])
        sx, sy = int(rng.integers(0, W - sw + 1)), int(rng.integers(0, H - sh + 1))
        source = np.ascontiguousarray(image[sy:sy + sh, sx:sx + sw])
        patch = cv2.resize(source, (pw, ph), interpolation=cv2.INTER_LINEAR)
        x0, y0 = int(rng.integers(0, S - pw + 1)), int(rng.integers(0, S - ph + 1))
        mask = np.ones((ph, pw), bool)
        if rng.random() < 0.5:
            yy, xx = np.mgrid[:ph, :pw]
            mask = ((xx + 0.5 - pw / 2) / (pw / 2)) ** 2 + ((yy + 0.5 - ph / 2) / (ph / 2)) ** 2 <= 1.0
        region = out[y0:y0 + ph, x0:x0 + pw]
        region[mask] = patch[mask]
    return out


def occlude_box_edge(
    image: np.ndarray, bbox: np.ndarray, others: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Occlusion as a detector sees it: an elliptical occluder pressed against one side of the object's visible
    box (x, y, w, h) in the full image (H, W, 3), and the box cut back to the part left uncovered.

    `paste_occluders` covers part of a crop whose box stays the full object's; a real occluder also shrinks the
    visible box, and the depth, read from the box's size, must then come from what is left. The occluder's
    texture is another object's box (`others`, (N, 4) visible boxes in the same image) or, without one, a
    random stretch of the image away from the target. Returns the image (a copy when changed) and the cut box;
    the box assumes the object fills it along the uncut axis (the same slack a detector's box has).
    """
    if cfg.edge_occluder_prob <= 0 or rng.random() >= cfg.edge_occluder_prob:  # off: no draw
        return image, bbox
    H, W = image.shape[:2]
    axis, from_high = int(rng.integers(2)), bool(rng.integers(2))  # axis 0 cuts x, 1 cuts y
    lo, length = float(bbox[axis]), float(bbox[2 + axis])
    o_lo, o_len = float(bbox[1 - axis]), float(bbox[3 - axis])
    depth = rng.uniform(0.15, cfg.edge_occluder_max_cut) * length  # how far the occluder reaches in, mid-edge
    r_a = rng.uniform(0.5, 1.2) * length  # semi-axes: along the cut axis, and across it
    r_o = rng.uniform(0.8, 1.6) * o_len
    c_o = o_lo + o_len * (0.5 + rng.uniform(-0.25, 0.25))
    c_a = lo + depth - r_a if not from_high else lo + length - depth + r_a
    # the uncovered part starts where the ellipse reaches least far in over the box's span across the axis
    q = max(abs(o_lo - c_o), abs(o_lo + o_len - c_o))
    reach = r_a * np.sqrt(max(0.0, 1.0 - (q / r_o) ** 2))
    cut = (c_a + reach - lo) if not from_high else (lo + length - (c_a - reach))
    cut = float(np.clip(cut, 0.0, depth))
    box = np.asarray(bbox, np.float64).copy()
    if not from_high:
        box[axis] += cut
    box[2 + axis] -= cut

    centre = np.empty(2)
    centre[axis], centre[1 - axis] = c_a, c_o
    radii = np.empty(2)
    radii[axis], radii[1 - axis] = r_a, r_o
    x0, y0 = np.floor(centre - radii).astype(int).clip(0, [W, H])
    x1, y1 = np.ceil(centre + radii).astype(int).clip(0, [W, H])
    if x1 - x0 < 2 or y1 - y0 < 2:
        return image, bbox
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
    inside = ((xx - centre[0]) / radii[0]) ** 2 + ((yy - centre[1]) / radii[1]) ** 2 <= 1.0
    alpha = cv2.GaussianBlur(inside.astype(np.float32), (3, 3), 0)[..., None]  # an anti-aliased rim
    alpha[inside] = 1.0  # the rim falls outside the ellipse, so the pixels counted as covered stay covered
    source = _occluder_source(image, bbox, others, (x1 - x0, y1 - y0), rng)
    out = image.copy()
    region = out[y0:y1, x0:x1].astype(np.float32)
    out[y0:y1, x0:x1] = (region * (1 - alpha) + source.astype(np.float32) * alpha + 0.5).astype(np.uint8)
    return out, box


def _occluder_source(
    image: np.ndarray, bbox: np.ndarray, others: np.ndarray, size: tuple[int, int], rng: np.random.Generator
) -> np.ndarray:
    """A texture of `size` (w, h) px: another object's box from `others` when there is one (70 %), else a random
    region of the image overlapping the target's box by less than a third of its own area."""
    H, W = image.shape[:2]
    others = np.asarray(others, np.float64).reshape(-1, 4)
    if len(others) and rng.random() < 0.7:
        x, y, w, h = others[int(rng.integers(len(others)))]
    else:
        for _ in range(6):
            w = min(W, size[0] * rng.uniform(0.5, 2.0))
            h = min(H, size[1] * rng.uniform(0.5, 2.0))
            x, y = rng.uniform(0, W - w), rng.uniform(0, H - h)
            ix = max(0.0, min(x + w, bbox[0] + bbox[2]) - max(x, bbox[0]))
            iy = max(0.0, min(y + h, bbox[1] + bbox[3]) - max(y, bbox[1]))
            if ix * iy < w * h / 3:
                break
    xa, ya = int(np.clip(x, 0, W - 2)), int(np.clip(y, 0, H - 2))
    xb, yb = int(np.clip(np.ceil(x + w), xa + 2, W)), int(np.clip(np.ceil(y + h), ya + 2, H))
    patch = np.ascontiguousarray(image[ya:yb, xa:xb])
    if rng.random() < 0.5:
        patch = np.ascontiguousarray(patch[:, ::-1])
    return cv2.resize(patch, size, interpolation=cv2.INTER_LINEAR)
