"""The "shifted" rendering style: a test style that training renderings never have.

Used to measure how far a model generalises beyond this project's own look (`pvit6d synth --style
shifted`). Every part differs in kind from the default style, not only in its ranges:
- backgrounds: photographs (the sample photos shipped inside scikit-image: a cat, coffee, bricks,
  gravel, a street scene, ...) randomly cropped, scaled, turned and tinted, where the default style
  draws only procedural patterns;
- lights: one or two spot lights with a soft cone, aimed at the scene, and a coloured ambient, where
  the default style uses directional and point lights;
- sensor: signal-dependent (shot plus read) noise, vignetting, a lateral chromatic aberration and
  row banding, where the default style adds Gaussian noise, blur and JPEG artefacts.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import cv2
import numpy as np

# scikit-image's bundled sample photographs (in its wheel, no download), colour and grey.
PHOTOS = ("astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "coins.png", "grass.png",
          "gravel.png", "hubble_deep_field.jpg", "ihc.png", "motorcycle_left.png", "motorcycle_right.png",
          "rocket.jpg", "moon.png", "page.png", "clock_motion.png", "retina.jpg", "color.png")


class MissingPhotosError(RuntimeError):
    """The shifted style's photographs (scikit-image's sample data) are not installed."""


@functools.lru_cache(maxsize=1)
def _photos() -> tuple[np.ndarray, ...]:
    """The sample photographs as RGB uint8 arrays (loaded once per process)."""
    try:
        import skimage
    except ModuleNotFoundError:
        raise MissingPhotosError(
            "the shifted style draws its backgrounds from scikit-image's sample photos: pip install scikit-image "
            "(the project's render extra)"
        ) from None
    folder = Path(skimage.__file__).parent / "data"
    photos = []
    for name in PHOTOS:
        image = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if image is None:
            raise MissingPhotosError(f"sample photo {folder / name} is missing or unreadable")
        photos.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    return tuple(photos)


def photo_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random crop of a sample photograph (H, W, 3) uint8: scaled 1-3x, turned, flipped, tinted."""
    photos = _photos()
    photo = photos[int(rng.integers(len(photos)))]
    angle = rng.uniform(-30, 30) if rng.random() < 0.5 else 0.0
    # Scale so that the photo covers the whole output, then zoom in further.
    cover = max(height / photo.shape[0], width / photo.shape[1]) * (1 + abs(math.sin(math.radians(angle))))
    scale = cover * rng.uniform(1.0, 3.0)
    h, w = photo.shape[:2]
    centre = (rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h)
    A = cv2.getRotationMatrix2D(centre, angle, scale)
    A[:, 2] += (width / 2 - centre[0], height / 2 - centre[1])
    out = cv2.warpAffine(photo, A, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    tint = rng.uniform(0.7, 1.2, 3) * rng.uniform(0.5, 1.1)
    return np.clip(out.astype(np.float32) * tint, 0, 255).astype(np.uint8)


def spot_light_poses(rng: np.random.Generator, scene_depth: float, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """`count` spot lights (position mm, unit travel direction) above and around the camera, aimed near the scene."""
    poses = []
    for _ in range(count):
        position = rng.uniform([-1200.0, -1200.0, -400.0], [1200.0, 400.0, 0.3 * scene_depth])
        target = np.array([rng.uniform(-150, 150), rng.uniform(-150, 150), scene_depth])
        direction = target - position
        poses.append((position, direction / np.linalg.norm(direction)))
    return poses


def sensor_degrade(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Vignetting, lateral chromatic aberration, shot + read noise and row banding on an RGB uint8 image."""
    height, width = image.shape[:2]
    x = image.astype(np.float32)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xs - width / 2) ** 2 + (ys - height / 2) ** 2) / ((width / 2) ** 2 + (height / 2) ** 2)
    x *= (1.0 - rng.uniform(0.2, 0.5) * r2)[..., None]
    shift = rng.uniform(0.002, 0.006)  # red and blue magnified differently about the centre
    for channel, s in ((0, 1 + shift), (2, 1 - shift)):
        A = cv2.getRotationMatrix2D((width / 2, height / 2), 0.0, s)
        x[..., channel] = cv2.warpAffine(x[..., channel], A, (width, height), borderMode=cv2.BORDER_REFLECT)
    gain = rng.uniform(0.3, 1.5)  # electrons per grey level: lower means more shot noise
    x = rng.poisson(np.clip(x, 0, 255) * gain).astype(np.float32) / gain
    x += rng.normal(0, rng.uniform(1, 4), x.shape).astype(np.float32)
    x += rng.normal(0, rng.uniform(0.5, 3), (height, 1, 1)).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.uint8)
