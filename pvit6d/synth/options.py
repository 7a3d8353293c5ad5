"""`SynthOptions`: every knob of the synthetic scene generator, with LM-O-like defaults.

Ranges are (low, high) tuples sampled uniformly per image (integers inclusive). Distances in mm,
angles in degrees, pixel values on the 0..255 scale.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from pvit6d.synth.camera_setup import LMO_CAMERA, CameraIntrinsics

IMAGE_FORMATS = ("jpg", "png")
# "default": procedural backgrounds, directional and point lights, Gaussian noise, blur and JPEG (training).
# "shifted": photographs, spot lights, a sensor model (pvit6d/synth/shifted_style.py): a style to test on only.
STYLES = ("default", "shifted")
# "floating": objects at sampled view angles in free space (scene_sampling.py).
# "tabletop": objects resting on a textured plane seen from above, shadows (tabletop.py).
LAYOUTS = ("floating", "tabletop")
TABLE_FOOTPRINTS = ("circle", "outline")


class InvalidSynthOptionError(ValueError):
    """An option value outside what the generator can use (names the option and the value)."""


@dataclass(frozen=True)
class SynthOptions:
    """Scene sampling, appearance and output options of `generate_dataset`."""

    # Camera.
    camera: CameraIntrinsics = LMO_CAMERA
    focal_jitter: float = 0.0  # relative: f * U(1 - j, 1 + j)
    principal_jitter_px: float = 0.0  # c + U(-p, p) pixels

    # Objects and poses (LM-O test distribution: 346-1500 mm, elevation -14..89 deg).
    objects_per_image: tuple[int, int] = (3, 8)
    max_instances_per_object: int = 1
    distance_mm: tuple[float, float] = (350.0, 1500.0)  # |t|, camera centre to model origin
    elevation_deg: tuple[float, float] = (-15.0, 90.0)  # camera above the model's xy-plane
    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    inplane_deg: tuple[float, float] = (-90.0, 90.0)  # roll about the viewing ray
    border_overhang: float = 0.5  # centres may leave the image by this fraction of the projected radius
    cluster_probability: float = 0.5  # objects grouped around one point (more mutual occlusion)
    separation: float = 0.8  # bounding spheres may overlap down to this fraction of r1 + r2

    # Distractors (random primitives, in front of and behind the objects).
    distractors_per_image: tuple[int, int] = (0, 6)
    distractor_size_mm: tuple[float, float] = (15.0, 200.0)

    # Lights and materials.
    lights_per_image: tuple[int, int] = (1, 4)
    light_intensity: tuple[float, float] = (1.0, 5.0)  # pyrender directional-light units
    ambient: tuple[float, float] = (0.05, 0.5)
    light_colour_jitter: float = 0.15  # per-channel deviation from white
    object_colour_jitter: float = 0.15  # per-channel tint on the mesh colours
    object_brightness: tuple[float, float] = (0.7, 1.3)
    metallic: tuple[float, float] = (0.0, 0.3)
    roughness: tuple[float, float] = (0.3, 1.0)

    # Image degradations (applied after compositing on the background).
    degrade: bool = True
    noise_sigma: tuple[float, float] = (0.0, 8.0)  # Gaussian sensor noise, 0..255 scale
    blur_probability: float = 0.35  # half motion blur, half Gaussian blur
    motion_blur_px: tuple[int, int] = (3, 7)  # kernel length
    gaussian_blur_sigma: tuple[float, float] = (0.3, 1.2)
    jpeg_probability: float = 0.3  # re-encode at a low quality before saving
    jpeg_artifact_quality: tuple[int, int] = (30, 90)
    colour_shift: float = 1.0  # strength of gains / gamma / saturation / hue changes (0 = none)

    style: str = "default"  # one of STYLES

    # Layout (the table-top layout ignores elevation_deg, azimuth_deg and inplane_deg: objects rest on
    # the plane in stable poses, turned about its normal; the camera looks down at it).
    layout: str = "floating"  # one of LAYOUTS
    table_elevation_deg: tuple[float, float] = (10.0, 80.0)  # camera above the table plane
    table_roll_deg: tuple[float, float] = (-30.0, 30.0)  # camera roll about its optical axis
    table_tile_mm: tuple[float, float] = (250.0, 1000.0)  # side of one repeat of the table texture
    table_upright: float = 0.0  # share of objects standing on their own base (model +z up), not dropped
    # How objects on the table are kept apart: "circle", their footprints' bounding circles at least
    # `separation` times the sum of their radii apart; "outline", only their footprints' convex outlines may not
    # overlap, so they may stand side by side and hide each other as closely as real objects on a table do.
    table_footprint: str = "circle"  # one of TABLE_FOOTPRINTS
    # Grouped objects (cluster_probability) stand around one table point, each drawn from a normal of standard
    # deviation a * its footprint radius + b mm about it: (a, b).
    table_cluster_spread: tuple[float, float] = (0.35, 60.0)
    # Occluders made from the object meshes, standing between the camera and an object (table_occluders.py):
    # how many per image, and their diameter as a multiple of the hidden object's.
    occluders_per_image: tuple[int, int] = (0, 0)
    occluder_size: tuple[float, float] = (0.7, 1.6)

    # Output.
    images_per_scene: int = 1000
    image_format: str = "jpg"
    jpeg_quality: int = 95
    write_masks: bool = False  # mask_visib/<im_id>_<gt_id>.png
    min_visib_fract: float = 0.1  # test targets: instances at least this visible
    overwrite: bool = False

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                _check_range(f.name, value)
        _check_between("focal_jitter", self.focal_jitter, 0.0, 0.5)
        _check_between("principal_jitter_px", self.principal_jitter_px, 0.0, 1e4)
        _check_between("border_overhang", self.border_overhang, 0.0, 10.0)
        _check_between("cluster_probability", self.cluster_probability, 0.0, 1.0)
        _check_between("separation", self.separation, 0.0, 2.0)
        _check_between("blur_probability", self.blur_probability, 0.0, 1.0)
        _check_between("jpeg_probability", self.jpeg_probability, 0.0, 1.0)
        _check_between("colour_shift", self.colour_shift, 0.0, 3.0)
        _check_between("light_colour_jitter", self.light_colour_jitter, 0.0, 1.0)
        _check_between("object_colour_jitter", self.object_colour_jitter, 0.0, 1.0)
        _check_between("metallic", self.metallic[1], 0.0, 1.0)
        _check_between("roughness", self.roughness[1], 0.0, 1.0)
        _check_between("min_visib_fract", self.min_visib_fract, 0.0, 1.0)
        _check_between("jpeg_quality", self.jpeg_quality, 1, 100)
        _check_between("distance_mm[0]", self.distance_mm[0], 1.0, 1e6)
        _check_between("elevation_deg", self.elevation_deg[0], -90.0, 90.0)
        _check_between("elevation_deg", self.elevation_deg[1], -90.0, 90.0)
        _check_between("jpeg_artifact_quality", self.jpeg_artifact_quality[0], 1, 100)
        _check_between("jpeg_artifact_quality", self.jpeg_artifact_quality[1], 1, 100)
        if self.objects_per_image[0] < 1:
            raise InvalidSynthOptionError(f"objects_per_image must start at 1 or more, got {self.objects_per_image}")
        if self.max_instances_per_object < 1:
            raise InvalidSynthOptionError(
                f"max_instances_per_object must be at least 1, got {self.max_instances_per_object}"
            )
        if self.images_per_scene < 1:
            raise InvalidSynthOptionError(f"images_per_scene must be at least 1, got {self.images_per_scene}")
        if self.style not in STYLES:
            raise InvalidSynthOptionError(f"style must be one of {STYLES}, got {self.style!r}")
        if self.layout not in LAYOUTS:
            raise InvalidSynthOptionError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        _check_between("table_elevation_deg", self.table_elevation_deg[0], 1.0, 90.0)
        _check_between("table_elevation_deg", self.table_elevation_deg[1], 1.0, 90.0)
        _check_between("table_upright", self.table_upright, 0.0, 1.0)
        if min(self.table_cluster_spread) < 0:
            raise InvalidSynthOptionError(f"table_cluster_spread must be >= 0, got {self.table_cluster_spread}")
        if self.table_footprint not in TABLE_FOOTPRINTS:
            raise InvalidSynthOptionError(
                f"table_footprint must be one of {TABLE_FOOTPRINTS}, got {self.table_footprint!r}"
            )
        if self.occluders_per_image[1] > 0 and self.layout != "tabletop":
            raise InvalidSynthOptionError(
                f"occluders_per_image {self.occluders_per_image} needs layout 'tabletop', got {self.layout!r}"
            )
        if self.occluder_size[0] <= 0:
            raise InvalidSynthOptionError(f"occluder_size must be positive, got {self.occluder_size}")
        if self.table_tile_mm[0] <= 0:
            raise InvalidSynthOptionError(f"table_tile_mm must be positive, got {self.table_tile_mm}")
        if self.image_format not in IMAGE_FORMATS:
            raise InvalidSynthOptionError(f"image_format must be one of {IMAGE_FORMATS}, got {self.image_format!r}")
        if self.motion_blur_px[0] < 1:
            raise InvalidSynthOptionError(f"motion_blur_px must be at least 1, got {self.motion_blur_px}")


def _check_range(name: str, value: tuple[Any, ...]) -> None:
    if len(value) != 2 or not all(isinstance(v, int | float) and math.isfinite(v) for v in value):
        raise InvalidSynthOptionError(f"{name} must be a (low, high) pair of finite numbers, got {value!r}")
    if value[0] > value[1]:
        raise InvalidSynthOptionError(f"{name} must have low <= high, got {value!r}")
    if value[0] < 0 and name not in ("elevation_deg", "azimuth_deg", "inplane_deg", "table_roll_deg"):
        raise InvalidSynthOptionError(f"{name} must not be negative, got {value!r}")


def _check_between(name: str, value: float, low: float, high: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
        raise InvalidSynthOptionError(f"{name} must lie in [{low}, {high}], got {value!r}")


def make_options(**overrides: Any) -> SynthOptions:
    """SynthOptions with `overrides`; unknown names are errors (listing the known ones)."""
    known = {f.name for f in dataclasses.fields(SynthOptions)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise InvalidSynthOptionError(f"unknown synth option(s) {unknown}; known options: {sorted(known)}")
    return SynthOptions(**overrides)


def options_to_json(options: SynthOptions) -> dict[str, Any]:
    """Plain-JSON view of the options (tuples become lists, the camera a dict)."""
    return {
        f.name: (dataclasses.asdict(v) if dataclasses.is_dataclass(v) else list(v) if isinstance(v, tuple) else v)
        for f in dataclasses.fields(options)
        for v in [getattr(options, f.name)]
    }
