"""The pool of distractor primitives: unit-size shapes with fixed colour patterns.

Each render worker builds the same pool (fixed seed, independent of the image seed) once; a scene
picks some of them and gives each a pose, a per-axis scale and a colour (`scene_sampling`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

POOL_SEED = 20240601
SHAPES = ("box", "sphere", "cylinder", "cone", "capsule", "torus", "blob", "plate")
SMOOTH_ANGLE = math.radians(30.0)


@dataclass(frozen=True, eq=False)
class DistractorShape:
    """A unit-size primitive centred at its origin.

    vertices (N, 3) float32 (split at sharp edges), normals (N, 3) float32, faces (F, 3) int32,
    pattern (N,) float32 in [0.25, 1] multiplying the scene-chosen colour; radius = max |vertex|;
    colours (N, 3) float32 linear RGB, where the shape has colours of its own (the mesh occluders of
    `table_occluders`), used in place of the pattern.
    """

    name: str
    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    pattern: np.ndarray
    radius: float
    colours: np.ndarray | None = None


def _primitive(name: str, rng: np.random.Generator) -> trimesh.Trimesh:
    if name == "box":
        mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    elif name == "plate":
        mesh = trimesh.creation.box(extents=(1.0, 1.0, 0.08))
    elif name == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    elif name == "cylinder":
        mesh = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=40)
    elif name == "cone":
        mesh = trimesh.creation.cone(radius=0.5, height=1.0, sections=40)
        mesh.apply_translation((0.0, 0.0, -0.5))
    elif name == "capsule":
        mesh = trimesh.creation.capsule(radius=0.25, height=0.5, count=(24, 24))
    elif name == "torus":
        mesh = trimesh.creation.torus(major_radius=0.35, minor_radius=0.12, major_sections=40, minor_sections=16)
    elif name == "blob":
        mesh = trimesh.convex.convex_hull(rng.normal(size=(40, 3)))
    else:  # pragma: no cover - SHAPES lists every name
        raise ValueError(f"unknown distractor shape {name!r}; known: {SHAPES}")
    mesh.apply_translation(-mesh.bounds.mean(0))
    mesh.apply_scale(1.0 / max(mesh.extents.max(), 1e-9))
    mesh = mesh.subdivide_to_size(0.12, max_iter=6)
    return trimesh.graph.smooth_shade(mesh, angle=SMOOTH_ANGLE, facet_minarea=None)


def _pattern(vertices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A colour modulation over the surface: plain, stripes, two-tone or blotches."""
    kind = rng.integers(4)
    if kind == 0:
        p = np.ones(len(vertices))
    elif kind == 1:
        axis = rng.normal(size=3)
        phase = vertices @ (axis / np.linalg.norm(axis)) * rng.uniform(6.0, 25.0)
        p = (np.sin(phase) > 0).astype(np.float64)
    elif kind == 2:
        axis = rng.normal(size=3)
        p = (vertices @ axis > rng.uniform(-0.2, 0.2)).astype(np.float64)
    else:
        p = np.zeros(len(vertices))
        for _ in range(4):
            direction = rng.normal(size=3)
            p += np.sin(vertices @ direction * rng.uniform(3.0, 12.0) + rng.uniform(0, 2 * np.pi))
        p = (p - p.min()) / max(np.ptp(p), 1e-9)
    return (0.25 + 0.75 * p).astype(np.float32)


def build_distractor_pool(size: int = 16) -> list[DistractorShape]:
    """`size` shapes cycling through SHAPES, each with its own pattern; deterministic."""
    rng = np.random.default_rng(POOL_SEED)
    pool = []
    for i in range(size):
        name = SHAPES[i % len(SHAPES)]
        mesh = _primitive(name, rng)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        pool.append(
            DistractorShape(
                name=name,
                vertices=vertices.astype(np.float32),
                normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
                faces=np.asarray(mesh.faces, dtype=np.int32),
                pattern=_pattern(vertices, rng),
                radius=float(np.linalg.norm(vertices, axis=1).max()),
            )
        )
    return pool
