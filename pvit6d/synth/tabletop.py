"""Table-top scenes: objects resting in stable poses on a textured support plane, seen from above.

The real LM-O images show objects standing on a table among other objects, lit from above and
casting shadows, from a camera 12 to 73 degrees above the table (5th to 95th percentile) with a small roll. This layout
builds such scenes (`SynthOptions.layout = "tabletop"`); the floating layout of `scene_sampling`
stays the default.

Frames: the table frame has its origin on the plane, z along the plane's normal (up), in mm. The
camera is placed in it by elevation, azimuth, distance and roll about a look-at point on the
plane; everything is then expressed in the OpenCV camera frame, as in `scene_sampling`, so the
renderer and the annotations need nothing new but the plane itself (`TablePlacement`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from pvit6d.synth.camera_setup import CameraIntrinsics, jitter_camera
from pvit6d.synth.options import SynthOptions
from pvit6d.synth.scene_sampling import (
    MIN_CLEARANCE_MM,
    PLACEMENT_TRIES,
    POINT_LIGHT_PROBABILITY,
    TABLE_TILES,
    DistractorPlacement,
    Light,
    ObjectPlacement,
    SceneSpec,
    TablePlacement,
    _distractor_scale,
    _hsv_to_rgb,
    _object_look,
    _sample_spot_lights,
    rotation_about_z,
)
from pvit6d.synth.table_occluders import sample_table_occluders

MAX_RESTING_POSES = 8
MIN_RESTING_PROBABILITY = 0.02


@dataclass(frozen=True, eq=False)
class RestingPoses:
    """The stable orientations of one model on a horizontal plane (table frame, z up).

    rotations (K, 3, 3): model-to-table rotations; heights (K,) mm: how far the model origin lies
    above the plane when the model rests on it; footprints (K,) mm: the largest horizontal
    distance of the model's surface from its origin; outlines (K of (M_k, 2) float32) mm: the convex outline of
    the model's footprint on the plane (its surface seen from above), about its origin; probabilities (K,): how
    often each is drawn (the quasi-static probability of landing in it, sums to 1). The last pose is the model's own
    upright one (identity rotation: its +z up, as BOP models of standing objects are built), with
    probability 0: drawn only by `SynthOptions.table_upright`.
    """

    rotations: np.ndarray
    heights: np.ndarray
    footprints: np.ndarray
    probabilities: np.ndarray
    outlines: tuple[np.ndarray, ...]


def resting_poses(vertices: np.ndarray) -> RestingPoses:
    """Stable resting poses of the convex hull of `vertices` (N, 3) mm (trimesh's quasi-static
    estimate), the most probable first, at most MAX_RESTING_POSES of probability >= 2 %."""
    hull = trimesh.convex.convex_hull(np.asarray(vertices, dtype=np.float64))
    transforms, probabilities = trimesh.poses.compute_stable_poses(hull, n_samples=1)
    order = np.argsort(-np.asarray(probabilities), kind="stable")
    keep = [i for i in order if probabilities[i] >= MIN_RESTING_PROBABILITY][:MAX_RESTING_POSES] or [order[0]]
    rotations = np.stack([np.asarray(transforms[i])[:3, :3] for i in keep] + [np.eye(3)])
    rested = np.einsum("kij,nj->kni", rotations, np.asarray(hull.vertices))
    heights = -rested[:, :, 2].min(axis=1)
    footprints = np.linalg.norm(rested[:, :, :2], axis=2).max(axis=1)
    outlines = tuple(cv2.convexHull(np.ascontiguousarray(r[:, :2], dtype=np.float32))[:, 0] for r in rested)
    p = np.asarray(probabilities, dtype=np.float64)[keep]
    return RestingPoses(rotations, heights, footprints, np.append(p / p.sum(), 0.0), outlines)


def outlines_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two convex outlines (N, 2) and (M, 2) float32 mm share more than 1 mm^2 (touching is allowed)."""
    return float(cv2.intersectConvexConvex(a, b)[0]) > 1.0


SLIDE_STEP_MM = 4.0
SLIDE_MAX_MM = 2000.0


def _slide_free(shape: np.ndarray, xy: np.ndarray, direction: float | None,
                others: list[np.ndarray]) -> np.ndarray | None:
    """The first position along `direction` (radians, in table xy) from `xy`, in steps of SLIDE_STEP_MM, where
    the outline `shape` (M, 2) about the origin overlaps none of `others`: objects of a group end up side by
    side (within a step of touching). None if there is none within SLIDE_MAX_MM; `direction` None tries `xy`
    alone."""
    steps = 1 if direction is None else int(SLIDE_MAX_MM / SLIDE_STEP_MM) + 1
    step = np.zeros(2) if direction is None else SLIDE_STEP_MM * np.array([math.cos(direction), math.sin(direction)])
    for i in range(steps):
        at = xy + i * step
        moved = shape + at.astype(np.float32)
        if not any(outlines_overlap(moved, other) for other in others):
            return at
    return None


def table_camera(
    elevation: float, azimuth: float, distance: float, roll: float
) -> tuple[np.ndarray, np.ndarray]:
    """Table-to-camera transform (R (3, 3), t (3,) mm) of an OpenCV camera `distance` mm from the
    table origin, `elevation` radians above the plane at `azimuth`, looking at the origin with the
    table's up direction up in the image, then rolled about its optical axis so that the table's up
    direction appears turned by `roll` radians from image up towards image right (+x)."""
    ce, se = math.cos(elevation), math.sin(elevation)
    centre = distance * np.array([ce * math.cos(azimuth), ce * math.sin(azimuth), se])
    z_c = -centre / distance
    x_c = np.cross(z_c, [0.0, 0.0, 1.0])
    x_c /= np.linalg.norm(x_c)
    y_c = np.cross(z_c, x_c)
    cr, sr = math.cos(roll), math.sin(roll)
    R = np.stack([cr * x_c - sr * y_c, sr * x_c + cr * y_c, z_c])  # rows: camera axes in table coordinates
    return R, -R @ centre


def _table_point(camera: CameraIntrinsics, R: np.ndarray, t: np.ndarray, u: float, v: float) -> np.ndarray | None:
    """Where the ray through pixel (u, v) meets the plane z = 0 (table frame), or None above the horizon."""
    ray = R.T @ np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
    centre = -R.T @ t
    if ray[2] > -1e-3:
        return None
    return centre - centre[2] / ray[2] * ray


def sample_tabletop_scene(
    rng: np.random.Generator,
    resting: Sequence[RestingPoses],
    radii: Sequence[float],
    distractor_half_extents: np.ndarray,
    options: SynthOptions,
) -> SceneSpec:
    """Draw one table-top scene.

    resting: the resting poses of each model, in model order; radii: bounding radius (mm) of each
    model; distractor_half_extents (M, 3): half the extents of each unit-size distractor primitive.
    Objects sit in one of their resting poses (upright with probability `table_upright`), turned about
    the vertical, at table points seen through random pixels (or around one point with
    `cluster_probability`), their footprints apart: their bounding circles (`table_footprint = "circle"`) or
    only their outlines (`"outline"`).
    """
    camera = jitter_camera(options.camera, rng, options.focal_jitter, options.principal_jitter_px)
    elevation = math.radians(rng.uniform(*options.table_elevation_deg))
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    distance = rng.uniform(*options.distance_mm)
    roll = math.radians(rng.uniform(*options.table_roll_deg))
    R_ct, t_ct = table_camera(elevation, azimuth, distance, roll)

    slots = len(radii) * options.max_instances_per_object
    n_objects = min(int(rng.integers(options.objects_per_image[0], options.objects_per_image[1] + 1)), slots)
    chosen = rng.choice(slots, size=n_objects, replace=False)
    cluster = None
    if rng.random() < options.cluster_probability:
        cluster = _table_point(camera, R_ct, t_ct, rng.uniform(0.25, 0.75) * camera.width,
                               rng.uniform(0.3, 0.8) * camera.height)
    placed: list[tuple[np.ndarray, float]] = []  # table xy and footprint radius
    outlines: list[np.ndarray] = []  # the placed objects' footprint outlines in table xy (outline mode)
    by_outline = options.table_footprint == "outline"
    objects: list[ObjectPlacement] = []
    for slot_index in chosen:
        model_index, slot = divmod(int(slot_index), options.max_instances_per_object)
        poses = resting[model_index]
        for _ in range(PLACEMENT_TRIES):
            if rng.random() < options.table_upright:
                k = len(poses.probabilities) - 1
            else:
                k = int(rng.choice(len(poses.probabilities), p=poses.probabilities))
            if cluster is not None:
                a, b = options.table_cluster_spread
                point = cluster + np.append(rng.normal(0.0, a * poses.footprints[k] + b, 2), 0.0)
            else:
                point = _table_point(camera, R_ct, t_ct, rng.uniform(0, camera.width), rng.uniform(0, camera.height))
            if point is None:
                continue
            xy, footprint = point[:2], float(poses.footprints[k])
            if by_outline:
                turn = rotation_about_z(rng.uniform(0.0, 2.0 * math.pi))
                shape = poses.outlines[k] @ turn[:2, :2].T.astype(np.float32)
                # a grouped object slides away from the group's point until it touches the others
                direction = rng.uniform(0.0, 2.0 * math.pi) if cluster is not None else None
                at = _slide_free(shape, xy, direction, outlines)
                free = at is not None
                if free:
                    xy, outline = at, shape + at.astype(np.float32)
            else:
                free = all(np.linalg.norm(xy - q) >= options.separation * (footprint + r) for q, r in placed)
                turn = rotation_about_z(rng.uniform(0.0, 2.0 * math.pi)) if free else None
            if free:
                R_to = turn @ poses.rotations[k]
                t = R_ct @ np.array([xy[0], xy[1], poses.heights[k]]) + t_ct
                if t[2] >= float(radii[model_index]) + MIN_CLEARANCE_MM:
                    break
        else:
            continue  # no room left for this object: the image gets one object fewer
        placed.append((xy, footprint))
        if by_outline:
            outlines.append(outline)
        objects.append(ObjectPlacement(model_index, slot, R_ct @ R_to, t, *_object_look(rng, options)))

    occluders = ()
    if options.occluders_per_image[1] > 0:  # no draws without occluders: those scenes keep their bytes
        targets = [(o.model_index, xy, r) for o, (xy, r) in zip(objects, placed, strict=True)]
        occluders = sample_table_occluders(rng, R_ct, t_ct, targets, resting, [2.0 * r for r in radii], placed,
                                           options.occluders_per_image, options.occluder_size)
    distractors = _table_distractors(rng, camera, R_ct, t_ct, distractor_half_extents, options, placed)
    depth = float(np.mean([o.t[2] for o in objects])) if objects else distance
    lights = _sample_spot_lights(rng, options, depth) if options.style == "shifted" else _overhead_lights(
        rng, options, R_ct, t_ct
    )
    ambient = rng.uniform(*options.ambient) * np.clip(1.0 + rng.uniform(-0.1, 0.1, 3), 0.0, None)
    tile = rng.uniform(*options.table_tile_mm)
    table = TablePlacement(
        R=R_ct,
        t=t_ct,
        size_mm=TABLE_TILES * tile,
        colour_factor=rng.uniform(0.6, 1.2) * (1.0 + rng.uniform(-0.1, 0.1, 3)),
    )
    return SceneSpec(camera, tuple(objects), distractors, lights, ambient, table, occluders)


def _table_distractors(
    rng: np.random.Generator,
    camera: CameraIntrinsics,
    R_ct: np.ndarray,
    t_ct: np.ndarray,
    half_extents: np.ndarray,
    options: SynthOptions,
    placed: list[tuple[np.ndarray, float]],
) -> tuple[DistractorPlacement, ...]:
    """Distractor primitives standing on the table (turned about the vertical), clear of the objects."""
    count = min(int(rng.integers(options.distractors_per_image[0], options.distractors_per_image[1] + 1)),
                len(half_extents))
    out = []
    for pool_index in rng.choice(len(half_extents), size=count, replace=False):
        scale = _distractor_scale(rng, options)
        half = np.asarray(half_extents[pool_index]) * scale
        footprint = float(np.linalg.norm(half[:2]))
        for _ in range(10):
            point = _table_point(camera, R_ct, t_ct, rng.uniform(-0.1, 1.1) * camera.width,
                                 rng.uniform(-0.1, 1.1) * camera.height)
            if point is not None and all(np.linalg.norm(point[:2] - q) >= footprint + r for q, r in placed):
                break
        else:
            continue
        placed.append((point[:2], footprint))
        R_tw = rotation_about_z(rng.uniform(0.0, 2.0 * math.pi))
        out.append(
            DistractorPlacement(
                pool_index=int(pool_index),
                R=R_ct @ R_tw,
                t=R_ct @ np.array([point[0], point[1], half[2]]) + t_ct,
                scale=scale,
                colour=_hsv_to_rgb(rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(0.1, 1.0)),
                metallic=float(rng.uniform(0.0, 0.8)),
                roughness=float(rng.uniform(0.2, 1.0)),
            )
        )
    return tuple(out)


def _overhead_lights(
    rng: np.random.Generator, options: SynthOptions, R_ct: np.ndarray, t_ct: np.ndarray
) -> tuple[Light, ...]:
    """Room lights from above the table: directional (30 to 90 degrees above the plane) or point
    lights 0.5 to 2 m above it; colours as in the floating layout, converted to the camera frame."""
    count = int(rng.integers(options.lights_per_image[0], options.lights_per_image[1] + 1))
    lights = []
    for _ in range(count):
        colour = np.clip(1.0 + rng.uniform(-1, 1, 3) * options.light_colour_jitter, 0.05, None)
        colour = colour / colour.max()
        intensity = rng.uniform(*options.light_intensity) / math.sqrt(count)
        if rng.random() < POINT_LIGHT_PROBABILITY:
            position = np.array([rng.uniform(-1000, 1000), rng.uniform(-1000, 1000), rng.uniform(500, 2000)])
            reach2 = float(position @ position)
            lights.append(Light("point", R_ct @ position + t_ct, colour, intensity * reach2))
        else:
            el, az = math.radians(rng.uniform(30.0, 90.0)), rng.uniform(0.0, 2.0 * math.pi)
            source = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            lights.append(Light("directional", R_ct @ -source, colour, intensity))
    return tuple(lights)
