"""Random scene layouts: object poses, distractor placements, lights, material perturbations.

Everything is expressed in the OpenCV camera frame (x right, y down, z forward, mm); the world
frame of the rendered scene IS this camera frame, so an object's pose is its model-to-camera
transform x_cam = R x_model + t.

Object rotations follow the BOP description of the LM-O test poses: the camera sits on a sphere
around the object at (azimuth, elevation) in model coordinates (elevation measured from the
model's xy-plane towards +z), looks at the model origin with the model's +z pointing up in the
image, then rolls by the in-plane angle. That allocentric rotation is turned into the egocentric
model-to-camera rotation of an object seen off the optical axis by R = R_view(t) R_allo (DESIGN.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pvit6d.synth.camera_setup import CameraIntrinsics, jitter_camera
from pvit6d.synth.options import SynthOptions
from pvit6d.synth.shifted_style import spot_light_poses

MIN_CLEARANCE_MM = 20.0  # nearest surface of a bounding sphere in front of the camera
PLACEMENT_TRIES = 30
POINT_LIGHT_PROBABILITY = 0.25
TABLE_TILES = 8  # a table-top scene's plane repeats its texture this many times along each side


@dataclass(frozen=True)
class ObjectPlacement:
    """One object instance: model index, pose (R (3, 3), t (3,) mm) and material perturbation."""

    model_index: int
    slot: int  # which of the object's instance slots renders it
    R: np.ndarray
    t: np.ndarray
    colour_factor: np.ndarray  # (3,) multiplies the mesh colours (linear)
    metallic: float
    roughness: float


@dataclass(frozen=True)
class DistractorPlacement:
    """One distractor primitive from the renderer's pool: pose, per-axis scale, colour, material."""

    pool_index: int
    R: np.ndarray
    t: np.ndarray
    scale: np.ndarray  # (3,) applied in the primitive's own frame before R
    colour: np.ndarray  # (3,) linear RGB in [0, 1]
    metallic: float
    roughness: float


@dataclass(frozen=True)
class Light:
    """A light in the camera frame: 'directional' (travel direction), 'point' or 'spot' (position, mm)."""

    kind: str
    vector: np.ndarray  # direction of travel (unit) or position (mm)
    colour: np.ndarray  # (3,) in [0, 1]
    intensity: float  # pyrender units (point and spot lights already scaled by distance^2 in mm^2)
    direction: np.ndarray | None = None  # a spot light's axis (unit, direction of travel)


@dataclass(frozen=True)
class TablePlacement:
    """The support plane in the camera frame: a square of side `size_mm` centred at t (3,) mm,
    rotation R (3, 3) from the table frame (z = plane normal), texture repeated TABLE_TILES times
    along each side, tinted by colour_factor (3,) (linear); shaded as a diffuse surface."""

    R: np.ndarray
    t: np.ndarray
    size_mm: float
    colour_factor: np.ndarray


@dataclass(frozen=True)
class SceneSpec:
    """Everything the renderer needs for one image."""

    camera: CameraIntrinsics
    objects: tuple[ObjectPlacement, ...]
    distractors: tuple[DistractorPlacement, ...]
    lights: tuple[Light, ...]
    ambient: np.ndarray  # (3,)
    table: TablePlacement | None = None  # the support plane of a table-top scene
    occluders: tuple[DistractorPlacement, ...] = ()  # mesh occluders; pool_index = model index (table_occluders)


def view_rotation(t: np.ndarray) -> np.ndarray:
    """Rotation taking the optical axis (0, 0, 1) onto t / |t| along the shortest arc (numpy).

    Same formula as `pvit6d.geometry.allocentric.view_rotation` (torch), kept here so render
    workers do not import torch; exact identity on the optical axis.
    """
    x, y, c = np.asarray(t, dtype=np.float64) / np.linalg.norm(t)
    k = 1.0 / max(1.0 + c, 1e-12)
    return np.array(
        [
            [1.0 - k * x * x, -k * x * y, x],
            [-k * x * y, 1.0 - k * y * y, y],
            [-x, -y, 1.0 - k * (x * x + y * y)],
        ]
    )


def rotation_from_view_angles(azimuth: float, elevation: float, inplane: float) -> np.ndarray:
    """Allocentric model-to-camera rotation (3, 3) for a camera at (azimuth, elevation) radians.

    The camera centre lies along p = (cos el cos az, cos el sin az, sin el) from the model
    origin and looks at it (camera z = -p); camera x = (-sin az, cos az, 0) is horizontal, so the
    model's +z points up in the image before the in-plane roll (about the camera z axis).
    """
    ca, sa, ce, se = math.cos(azimuth), math.sin(azimuth), math.cos(elevation), math.sin(elevation)
    z_c = -np.array([ce * ca, ce * sa, se])
    x_c = np.array([-sa, ca, 0.0])
    y_c = np.cross(z_c, x_c)
    R_look = np.stack([x_c, y_c, z_c])  # rows: camera axes in model coordinates
    cr, sr = math.cos(inplane), math.sin(inplane)
    R_roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return R_roll @ R_look


def rotation_about_z(angle: float) -> np.ndarray:
    """Rotation (3, 3) by `angle` radians about the z axis (a turn about a table's normal)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed rotation (3, 3) from a normalised Gaussian quaternion (w, x, y, z)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _ray(camera: CameraIntrinsics, u: float, v: float) -> np.ndarray:
    d = np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
    return d / np.linalg.norm(d)


def _separated(centre: np.ndarray, radius: float, placed: list[tuple[np.ndarray, float]], factor: float) -> bool:
    return all(np.linalg.norm(centre - c) >= factor * (radius + r) for c, r in placed)


def _sample_object_pose(
    rng: np.random.Generator,
    camera: CameraIntrinsics,
    radius: float,
    options: SynthOptions,
    cluster: tuple[float, float, float] | None,
) -> tuple[np.ndarray, np.ndarray]:
    d_lo, d_hi = options.distance_mm
    distance = rng.uniform(d_lo, d_hi)
    if cluster is not None:  # near the cluster's depth; outside the range: the uniform draw
        near = cluster[2] * (1.0 + 0.12 * rng.normal())
        distance = near if d_lo <= near <= d_hi else distance
    distance = max(distance, radius + MIN_CLEARANCE_MM)
    r_px = camera.fx * radius / distance
    m = options.border_overhang * r_px
    u = rng.uniform(-m, camera.width - 1 + m)
    v = rng.uniform(-m, camera.height - 1 + m)
    if cluster is not None:  # around the cluster's centre pixel, as far as the image allows
        spread = 0.12 * camera.width
        near_u, near_v = cluster[0] + spread * rng.normal(), cluster[1] + spread * rng.normal()
        u = near_u if -m <= near_u <= camera.width - 1 + m else u
        v = near_v if -m <= near_v <= camera.height - 1 + m else v
    t = distance * _ray(camera, u, v)

    az = math.radians(rng.uniform(*options.azimuth_deg))
    sin_lo, sin_hi = (math.sin(math.radians(e)) for e in options.elevation_deg)
    el = math.asin(rng.uniform(sin_lo, sin_hi))  # uniform over the spherical zone's area
    roll = math.radians(rng.uniform(*options.inplane_deg))
    R = view_rotation(t) @ rotation_from_view_angles(az, el, roll)
    return R, t


def _sample_spot_lights(rng: np.random.Generator, options: SynthOptions, scene_depth: float) -> tuple[Light, ...]:
    """The shifted style's lights: one or two strongly coloured spot lights aimed at the scene."""
    count = int(rng.integers(1, 3))
    lights = []
    for position, direction in spot_light_poses(rng, scene_depth, count):
        colour = np.clip(rng.uniform(0.4, 1.0, 3), 0.05, None)
        reach2 = float(np.sum((position - np.array([0.0, 0.0, scene_depth])) ** 2))
        intensity = 2.0 * rng.uniform(*options.light_intensity) / math.sqrt(count)
        lights.append(Light("spot", position, colour / colour.max(), intensity * reach2, direction))
    return tuple(lights)


def _sample_lights(rng: np.random.Generator, options: SynthOptions, scene_depth: float) -> tuple[Light, ...]:
    if options.style == "shifted":
        return _sample_spot_lights(rng, options, scene_depth)
    count = int(rng.integers(options.lights_per_image[0], options.lights_per_image[1] + 1))
    lights = []
    for _ in range(count):
        warmth = rng.uniform(-0.6, 1.0)  # -1 cool blue-ish, +1 warm (indoor lamps: mostly warm)
        base = (
            np.array([1.0, 1.0 - 0.08 * warmth, 1.0 - 0.2 * warmth])
            if warmth > 0
            else np.array([1.0 + 0.15 * warmth, 1.0 + 0.05 * warmth, 1.0])
        )
        colour = np.clip(base + rng.uniform(-1, 1, 3) * options.light_colour_jitter, 0.05, None)
        colour = colour / colour.max()
        intensity = rng.uniform(*options.light_intensity) / math.sqrt(count)
        if rng.random() < POINT_LIGHT_PROBABILITY:
            position = rng.uniform([-800.0, -800.0, -300.0], [800.0, 800.0, 300.0])
            reach2 = float(np.sum((position - np.array([0.0, 0.0, scene_depth])) ** 2))
            lights.append(Light("point", position, colour, intensity * reach2))
        else:
            # Light arrives from the camera's side of the scene (source direction s, s_z < 0.3).
            while True:
                s = rng.normal(size=3)
                s /= np.linalg.norm(s)
                if s[2] < 0.3:
                    break
            lights.append(Light("directional", -s, colour, intensity))
    return tuple(lights)


def sample_scene(
    rng: np.random.Generator,
    radii: Sequence[float],
    distractor_radii: Sequence[float],
    options: SynthOptions,
) -> SceneSpec:
    """Draw one scene.

    radii: bounding radius (mm, half the diameter) of each model, in model order.
    distractor_radii: bounding radius of each unit-size distractor primitive in the pool.
    """
    camera = jitter_camera(options.camera, rng, options.focal_jitter, options.principal_jitter_px)
    n_models = len(radii)
    slots = n_models * options.max_instances_per_object
    lo, hi = options.objects_per_image
    n_objects = min(int(rng.integers(lo, hi + 1)), slots)
    chosen = rng.choice(slots, size=n_objects, replace=False)

    cluster = None
    if rng.random() < options.cluster_probability:
        cluster = (
            rng.uniform(0.2, 0.8) * camera.width,
            rng.uniform(0.2, 0.8) * camera.height,
            rng.uniform(*options.distance_mm),
        )

    placed: list[tuple[np.ndarray, float]] = []
    objects: list[ObjectPlacement] = []
    for slot_index in chosen:
        model_index, slot = divmod(int(slot_index), options.max_instances_per_object)
        radius = float(radii[model_index])
        for _ in range(PLACEMENT_TRIES):
            R, t = _sample_object_pose(rng, camera, radius, options, cluster)
            if _separated(t, radius, placed, options.separation):
                break
        else:
            continue  # no room left for this object: the image gets one object fewer
        placed.append((t, radius))
        objects.append(ObjectPlacement(model_index, slot, R, t, *_object_look(rng, options)))

    distractors = _sample_distractors(rng, camera, distractor_radii, options, placed)
    depth = float(np.mean([t[2] for t, _ in placed])) if placed else float(np.mean(options.distance_mm))
    lights = _sample_lights(rng, options, depth)
    tint = 0.35 if options.style == "shifted" else 0.1  # the shifted style's ambient is coloured
    ambient = rng.uniform(*options.ambient) * np.clip(1.0 + rng.uniform(-tint, tint, 3), 0.0, None)
    return SceneSpec(camera, tuple(objects), distractors, lights, ambient)


def _sample_distractors(
    rng: np.random.Generator,
    camera: CameraIntrinsics,
    pool_radii: Sequence[float],
    options: SynthOptions,
    placed: list[tuple[np.ndarray, float]],
) -> tuple[DistractorPlacement, ...]:
    lo, hi = options.distractors_per_image
    count = min(int(rng.integers(lo, hi + 1)), len(pool_radii))
    if count == 0:
        return ()
    d_lo, d_hi = options.distance_mm
    out = []
    for pool_index in rng.choice(len(pool_radii), size=count, replace=False):
        scale = _distractor_scale(rng, options)
        radius = float(pool_radii[pool_index] * np.max(scale))
        for _ in range(10):
            distance = max(rng.uniform(0.7 * d_lo, 1.4 * d_hi), radius + MIN_CLEARANCE_MM)
            u = rng.uniform(-0.1, 1.1) * camera.width
            v = rng.uniform(-0.1, 1.1) * camera.height
            t = distance * _ray(camera, u, v)
            if _separated(t, radius, placed, 1.0):
                break
        else:
            continue
        placed.append((t, radius))
        hue = rng.uniform(0.0, 1.0)
        colour = _hsv_to_rgb(hue, rng.uniform(0.0, 1.0), rng.uniform(0.1, 1.0))
        out.append(
            DistractorPlacement(
                pool_index=int(pool_index),
                R=random_rotation(rng),
                t=t,
                scale=scale,
                colour=colour,
                metallic=float(rng.uniform(0.0, 0.8)),
                roughness=float(rng.uniform(0.2, 1.0)),
            )
        )
    return tuple(out)


def _object_look(rng: np.random.Generator, options: SynthOptions) -> tuple[np.ndarray, float, float]:
    """An object's material perturbation: colour factor (3,), metallic, roughness."""
    j = options.object_colour_jitter
    factor = rng.uniform(*options.object_brightness) * (1.0 + rng.uniform(-j, j, 3))
    return factor, float(rng.uniform(*options.metallic)), float(rng.uniform(*options.roughness))


def _distractor_scale(rng: np.random.Generator, options: SynthOptions) -> np.ndarray:
    """Per-axis scale (3,) mm of a unit distractor primitive: a log-uniform size, each axis 0.35 to 1 of it."""
    s_lo, s_hi = options.distractor_size_mm
    size = math.exp(rng.uniform(math.log(max(s_lo, 1e-3)), math.log(max(s_hi, 1e-3))))
    return size * rng.uniform(0.35, 1.0, 3)


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """HSV in [0, 1] -> RGB (3,) in [0, 1]."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - math.floor(h * 6.0)
    p, q, r = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return np.array([(v, r, p), (q, v, p), (p, v, r), (p, q, v), (r, p, v), (v, p, q)][i])
