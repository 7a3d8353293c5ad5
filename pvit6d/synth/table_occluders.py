"""Occluders made from the object meshes: real-looking things standing in front of the objects on a table.

In the real LM-O scenes the objects are hidden by other objects (the bench vise, each other, the desk's
clutter), not by geometric primitives. With `SynthOptions.occluders_per_image` a table-top scene gets copies of
the loaded object meshes, in their own colours or tinted, scaled to `occluder_size` times the diameter of the
object they stand in front of, resting on the table between the camera and that object so that they hide part
of it. They are drawn like distractors: never annotated, but they cover the objects in the instance map, so the
objects' visible fractions and boxes count them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from pvit6d.synth.distractors import DistractorShape
from pvit6d.synth.scene_sampling import MIN_CLEARANCE_MM, DistractorPlacement, _hsv_to_rgb, rotation_about_z
from pvit6d.synth.table_shading import srgb_to_linear

if TYPE_CHECKING:
    from pvit6d.synth.mesh_loading import ObjectModel

OWN_COLOUR_PROBABILITY = 0.5  # otherwise tinted by a random colour
PLACEMENT_TRIES = 10
# How far an occluder stands from its target, in units of the sum of their footprint radii: the radii bound the
# footprints from outside, so a little under 1 still leaves the shapes apart nearly always, and the nearer it
# stands the more of the target it hides from a camera looking down.
TARGET_GAP = (0.75, 1.2)


def occluder_shapes(models: Sequence[ObjectModel]) -> list[DistractorShape]:
    """One occluder shape per model: its mesh in model coordinates (mm, scale 1 = the object's own size)
    with its own vertex colours (linear RGB)."""
    shapes = []
    for model in models:
        vertices = np.asarray(model.vertices, dtype=np.float32)
        shapes.append(
            DistractorShape(
                name=f"obj_{model.obj_id:06d}",
                vertices=vertices,
                normals=np.asarray(model.normals, dtype=np.float32),
                faces=np.asarray(model.render_faces, dtype=np.int32),
                pattern=np.ones(len(vertices), dtype=np.float32),
                radius=float(np.linalg.norm(vertices, axis=1).max()),
                colours=srgb_to_linear(model.colours[:, :3] / 255.0).astype(np.float32),
            )
        )
    return shapes


def sample_table_occluders(
    rng: np.random.Generator,
    R_ct: np.ndarray,
    t_ct: np.ndarray,
    targets: Sequence[tuple[int, np.ndarray, float]],
    resting: Sequence[Any],
    diameters: Sequence[float],
    placed: list[tuple[np.ndarray, float]],
    count_range: tuple[int, int],
    size_range: tuple[float, float],
) -> tuple[DistractorPlacement, ...]:
    """Occluders for one table-top scene; `pool_index` is the model index of the mesh used.

    R_ct (3, 3), t_ct (3,) mm: table-to-camera pose; targets: (model index, table xy (2,) mm, footprint radius
    mm) of each placed object, in the order of the first entries of `placed`; resting (`tabletop.RestingPoses`,
    not imported: tabletop imports this module) / diameters (mm): per model; placed: (table xy, footprint
    radius) of everything on the table, extended with each occluder placed. An occluder picks a target, stands
    on the table between it and the camera (TARGET_GAP from it, shifted sideways by up to 0.8 of their radii),
    in one of its model's stable poses turned about the vertical, at `size_range` times the target's diameter;
    at most one copy of each model per image.
    """
    if not targets:
        return ()
    camera_xy = (-R_ct.T @ t_ct)[:2]
    count = min(int(rng.integers(count_range[0], count_range[1] + 1)), len(resting))
    used: set[int] = set()
    out = []
    for _ in range(count):
        target = int(rng.integers(len(targets)))
        target_model, target_xy, target_r = targets[target]
        free_models = [m for m in range(len(resting)) if m not in used]
        others = [m for m in free_models if m != target_model] or free_models
        model = others[int(rng.integers(len(others)))]
        poses = resting[model]
        k = int(rng.choice(len(poses.probabilities), p=poses.probabilities))
        scale = rng.uniform(*size_range) * diameters[target_model] / diameters[model]
        radius = float(poses.footprints[k]) * scale
        towards = camera_xy - target_xy
        towards = towards / max(float(np.linalg.norm(towards)), 1e-9)
        aside = np.array([-towards[1], towards[0]])
        reach = target_r + radius
        for _ in range(PLACEMENT_TRIES):
            xy = target_xy + towards * reach * rng.uniform(*TARGET_GAP) + aside * reach * rng.uniform(-0.8, 0.8)
            if np.linalg.norm(xy - target_xy) >= TARGET_GAP[0] * reach and all(
                np.linalg.norm(xy - q) >= r + radius for j, (q, r) in enumerate(placed) if j != target
            ):
                break
        else:
            continue
        turn = rotation_about_z(rng.uniform(0.0, 2.0 * math.pi))
        t = R_ct @ np.array([xy[0], xy[1], float(poses.heights[k]) * scale]) + t_ct
        if t[2] < diameters[model] * scale / 2 + MIN_CLEARANCE_MM:
            continue
        placed.append((xy, radius))
        used.add(model)
        if rng.random() < OWN_COLOUR_PROBABILITY:
            colour = rng.uniform(0.75, 1.15) * np.ones(3)
        else:
            colour = _hsv_to_rgb(rng.uniform(0.0, 1.0), rng.uniform(0.3, 1.0), rng.uniform(0.5, 1.0))
        out.append(
            DistractorPlacement(
                pool_index=model,
                R=R_ct @ turn @ poses.rotations[k],
                t=t,
                scale=np.full(3, scale),
                colour=colour,
                metallic=float(rng.uniform(0.0, 0.5)),
                roughness=float(rng.uniform(0.3, 1.0)),
            )
        )
    return tuple(out)
