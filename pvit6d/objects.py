"""Object registry: the objects of a dataset, read from a BOP `models/` folder.

`models/models_info.json` gives per object (mm): diameter, min_x/y/z, size_x/y/z and optional
`symmetries_discrete` / `symmetries_continuous`; `models/obj_{id:06d}.ply` is the mesh (mm).
Each object becomes an `ObjectInfo`; an `ObjectRegistry` holds them ordered by obj_id and maps
obj_id <-> class index 0..C-1 (the model's class order).

Units are checked on load: a diameter under 1 mm or over 10 m is an error (a mesh in metres has a
diameter of about 0.1), and the mesh's own diameter must agree with models_info.json.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from pvit6d.geometry.box3d import box_corners
from pvit6d.geometry.symmetry import symmetry_transforms

MIN_DIAMETER_MM = 1.0
MAX_DIAMETER_MM = 10_000.0
DIAMETER_TOLERANCE = 0.10
"""Relative disagreement allowed between the mesh's diameter and models_info.json's."""
HULL_DIRECTIONS = 256
"""Directions along which each object's extreme vertex is kept for the box fit (`hull_points`)."""

ContinuousSymmetry = tuple[tuple[float, float, float], tuple[float, float, float]]
"""(axis (3,), offset (3,) mm) of a continuous rotational symmetry, as in models_info.json."""


class UnknownObjectError(KeyError):
    """An obj_id that the registry does not hold."""

    def __str__(self) -> str:  # KeyError would print the message in quotes
        return str(self.args[0])


class ObjectUnitsError(ValueError):
    """A diameter outside [1 mm, 10 m], or a mesh whose size disagrees with models_info.json."""


class ModelsInfoError(ValueError):
    """A models_info.json entry with missing or malformed fields."""


def _frozen_array(values: Any, shape: tuple[int, ...], what: str, dtype: Any = np.float64) -> np.ndarray:
    try:
        a = np.array(values, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ModelsInfoError(f"{what} must be numeric with shape {shape}, got {values!r}") from exc
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ModelsInfoError(f"{what} must be finite with shape {shape}, got {a.tolist()}")
    a.setflags(write=False)
    return a


def check_diameter(diameter: float, where: str) -> float:
    """Return the diameter (mm) or raise ObjectUnitsError when it is outside [1 mm, 10 m]."""
    if not np.isfinite(diameter) or diameter < MIN_DIAMETER_MM:
        raise ObjectUnitsError(
            f"{where}: diameter {diameter!r} is under {MIN_DIAMETER_MM} mm; BOP models are in "
            "millimetres (mesh in metres?)"
        )
    if diameter > MAX_DIAMETER_MM:
        raise ObjectUnitsError(
            f"{where}: diameter {diameter!r} mm is over 10 m; BOP models are in millimetres "
            "(mesh in micrometres, or a wrong scale?)"
        )
    return float(diameter)


@dataclass(frozen=True, eq=False)
class ObjectInfo:
    """One object. Lengths in mm, model frame. Build with `from_model_info` or directly.

    extent (3,): size_x, size_y, size_z; box_min (3,): min_x, min_y, min_z.
    symmetries_discrete: 4x4 row-major matrices (16 floats each, t in mm) as in models_info.json.
    sym_R (S, 3, 3) / sym_t (S, 3) mm: the expanded symmetry set, identity first (derived).
    points (P, 3) float32: uniformly sampled surface points (for losses), or None.
    vertices (V, 3) float64: the mesh vertices as stored in the PLY (the point set the BOP toolkit
    evaluates ADD/ADD-S on), or None.
    hull_points (H, 3) float64: at most HULL_DIRECTIONS extreme vertices of the mesh, whose projection
    bounds the object's (geometry/box_fit.py), or None. Saved with checkpoints (`to_metadata`).
    """

    obj_id: int
    name: str
    diameter: float
    extent: np.ndarray
    box_min: np.ndarray
    symmetries_discrete: tuple[tuple[float, ...], ...] = ()
    symmetries_continuous: tuple[ContinuousSymmetry, ...] = ()
    points: np.ndarray | None = field(default=None, repr=False)
    vertices: np.ndarray | None = field(default=None, repr=False)
    hull_points: np.ndarray | None = field(default=None, repr=False)
    mesh_path: Path | None = None
    sym_R: np.ndarray = field(init=False, repr=False)
    sym_t: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        where = f"object {self.obj_id}"
        if isinstance(self.obj_id, bool) or not isinstance(self.obj_id, (int, np.integer)):
            raise ModelsInfoError(f"obj_id must be an int, got {self.obj_id!r}")
        object.__setattr__(self, "obj_id", int(self.obj_id))
        object.__setattr__(self, "diameter", check_diameter(float(self.diameter), where))
        object.__setattr__(self, "extent", _frozen_array(self.extent, (3,), f"{where} extent"))
        object.__setattr__(self, "box_min", _frozen_array(self.box_min, (3,), f"{where} box_min"))
        if np.any(self.extent <= 0):
            raise ModelsInfoError(
                f"{where}: extent (size_x, size_y, size_z) must be positive, got {self.extent.tolist()}"
            )
        for name in ("points", "vertices", "hull_points"):
            pts = getattr(self, name)
            if pts is not None:
                dtype = np.float32 if name == "points" else np.float64
                pts = np.array(pts, dtype=dtype)
                if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
                    raise ModelsInfoError(f"{where}: {name} must have shape (N, 3), got {pts.shape}")
                pts.setflags(write=False)
                object.__setattr__(self, name, pts)
        sym_R, sym_t = symmetry_transforms(self.model_info())
        sym_R.setflags(write=False)
        sym_t.setflags(write=False)
        object.__setattr__(self, "sym_R", sym_R)
        object.__setattr__(self, "sym_t", sym_t)

    @classmethod
    def from_model_info(
        cls, obj_id: int, info: Mapping[str, Any], name: str | None = None, **kwargs: Any
    ) -> ObjectInfo:
        """Build from one models_info.json entry (diameter, min_*, size_*, symmetries_*)."""
        try:
            diameter = float(info["diameter"])
            box_min = [float(info[k]) for k in ("min_x", "min_y", "min_z")]
            extent = [float(info[k]) for k in ("size_x", "size_y", "size_z")]
        except KeyError as exc:
            raise ModelsInfoError(
                f"models_info entry of object {obj_id} lacks field {exc.args[0]!r}"
            ) from exc
        except (TypeError, ValueError) as exc:
            raise ModelsInfoError(
                f"models_info entry of object {obj_id} has a non-numeric field: {exc}"
            ) from exc
        discrete = tuple(
            tuple(float(v) for v in np.asarray(s, dtype=np.float64).reshape(-1))
            for s in info.get("symmetries_discrete", ())
        )
        continuous = tuple(
            (tuple(float(v) for v in s["axis"]), tuple(float(v) for v in s["offset"]))
            for s in info.get("symmetries_continuous", ())
        )
        return cls(
            obj_id=obj_id,
            name=name if name is not None else f"obj_{obj_id:06d}",
            diameter=diameter,
            extent=extent,
            box_min=box_min,
            symmetries_discrete=discrete,
            symmetries_continuous=continuous,
            **kwargs,
        )  # type: ignore[arg-type]

    @property
    def symmetric(self) -> bool:
        """True when models_info.json lists any symmetry (ADD-S is used instead of ADD)."""
        return bool(self.symmetries_discrete or self.symmetries_continuous)

    @property
    def box_corners(self) -> np.ndarray:
        """(8, 3) model-frame box corners, mm: corner i = box_min + extent * (bx, by, bz), i = 4bx+2by+bz."""
        return box_corners(self.box_min, self.extent)

    def model_info(self) -> dict[str, Any]:
        """This object as a models_info.json entry."""
        info: dict[str, Any] = {"diameter": self.diameter}
        for axis, lo, size in zip("xyz", self.box_min.tolist(), self.extent.tolist(), strict=True):
            info[f"min_{axis}"] = lo
            info[f"size_{axis}"] = size
        if self.symmetries_discrete:
            info["symmetries_discrete"] = [list(s) for s in self.symmetries_discrete]
        if self.symmetries_continuous:
            info["symmetries_continuous"] = [
                {"axis": list(a), "offset": list(o)} for a, o in self.symmetries_continuous
            ]
        return info

    def to_metadata(self) -> dict[str, Any]:
        """JSON-serialisable: id, name, diameter, extent, box_min, symmetries_discrete/continuous and,
        where known, hull_points (mm, rounded to 0.01)."""
        info = self.model_info()
        hull = {} if self.hull_points is None else {"hull_points": np.round(self.hull_points, 2).tolist()}
        return {
            "id": self.obj_id,
            "name": self.name,
            "diameter": self.diameter,
            "extent": self.extent.tolist(),
            "box_min": self.box_min.tolist(),
            "symmetries_discrete": info.get("symmetries_discrete", []),
            "symmetries_continuous": info.get("symmetries_continuous", []),
            **hull,
        }

    @classmethod
    def from_metadata(cls, meta: Mapping[str, Any], **kwargs: Any) -> ObjectInfo:
        """Inverse of `to_metadata` (hull_points read back where saved; points and vertices None unless
        passed in kwargs)."""
        if "hull_points" in meta and "hull_points" not in kwargs:
            kwargs = {**kwargs, "hull_points": meta["hull_points"]}
        try:
            obj_id = meta["id"]
            box_min, extent = meta["box_min"], meta["extent"]
            info = {
                "diameter": meta["diameter"],
                **{f"min_{a}": v for a, v in zip("xyz", box_min, strict=True)},
                **{f"size_{a}": v for a, v in zip("xyz", extent, strict=True)},
                "symmetries_discrete": meta.get("symmetries_discrete", []),
                "symmetries_continuous": meta.get("symmetries_continuous", []),
            }
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelsInfoError(
                f"object metadata needs id, diameter, extent (3), box_min (3); got {dict(meta)!r} ({exc})"
            ) from exc
        return cls.from_model_info(int(obj_id), info, name=meta.get("name"), **kwargs)


def load_models_info(models_dir: Path) -> dict[int, dict[str, Any]]:
    """models_info.json of a BOP models folder as {obj_id: entry}."""
    path = Path(models_dir) / "models_info.json"
    if not path.is_file():
        raise FileNotFoundError(f"models_info.json not found: {path}")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ModelsInfoError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(raw, dict):
        raise ModelsInfoError(f"{path}: expected an object {{obj_id: info}}, got {type(raw).__name__}")
    out: dict[int, dict[str, Any]] = {}
    for key, entry in raw.items():
        try:
            obj_id = int(key)
        except ValueError as exc:
            raise ModelsInfoError(f"{path}: key {key!r} is not an integer object id") from exc
        if not isinstance(entry, dict):
            raise ModelsInfoError(f"{path}: entry {key!r} must be an object, got {entry!r}")
        out[obj_id] = entry
    return out


def mesh_path(models_dir: Path, obj_id: int) -> Path:
    """BOP mesh file name of an object: models/obj_{obj_id:06d}.ply."""
    return Path(models_dir) / f"obj_{obj_id:06d}.ply"


def load_mesh(path: Path) -> trimesh.Trimesh:
    """Read a PLY mesh as stored (no vertex merging or reordering, so vertices match the file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh not found: {path}")
    mesh = trimesh.load(path, process=False, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
        raise ModelsInfoError(f"{path}: not a triangle mesh with vertices")
    return mesh


def convex_hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """(H, 3) float64: the vertices of the convex hull of a point set (V, 3) (all of them if V < 5)."""
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) >= 5:
        # "QJ" joggles the input so that flat or degenerate point sets still have a hull
        v = v[ConvexHull(v, qhull_options="QJ").vertices]
    return v


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (mm); only convex-hull vertices can realise it."""
    v = convex_hull_vertices(vertices)
    return float(pdist(v).max()) if len(v) > 1 else 0.0


def hull_points(vertices: np.ndarray, n_directions: int = HULL_DIRECTIONS) -> np.ndarray:
    """(H, 3), H <= n_directions: the vertices of a point set (V, 3) farthest out along n_directions
    directions spread evenly over the sphere (a Fibonacci lattice), in vertex order.

    What bounds a projection is the object's extreme point along a direction (the normal of a plane
    through the camera centre), so these points give the projected box of the whole mesh closely: within
    1.5 % of its size for the LM-O meshes with 256 directions (tests/test_objects.py).
    """
    v = convex_hull_vertices(vertices)
    i = np.arange(n_directions) + 0.5
    polar, azimuth = np.arccos(1 - 2 * i / n_directions), np.pi * (1 + 5**0.5) * i
    directions = np.stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], 1
    )  # (D, 3)
    return v[np.unique(np.argmax((v - v.mean(0)) @ directions.T, axis=0))]


def check_mesh_diameter(vertices: np.ndarray, diameter: float, path: Path) -> float:
    """Unit check of a mesh (N, 3) against its models_info.json diameter (mm); returns the measured one."""
    measured = check_diameter(mesh_diameter(vertices), f"{path}")
    if abs(measured - diameter) > DIAMETER_TOLERANCE * diameter:
        raise ObjectUnitsError(
            f"{path}: mesh diameter {measured:.4g} disagrees with models_info.json diameter "
            f"{diameter:.4g} mm (ratio {measured / diameter:.4g}; 0.001 would mean a mesh in metres)"
        )
    return measured


def sample_surface_points(mesh: trimesh.Trimesh, n_points: int, seed: int) -> np.ndarray:
    """(n_points, 3) float32 points uniformly distributed over the surface (area-weighted), seeded."""
    rng = np.random.default_rng(seed)
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not areas.sum() > 0:
        raise ModelsInfoError("mesh has zero surface area; cannot sample points")
    faces = rng.choice(len(tri), size=n_points, p=areas / areas.sum())
    r1, r2 = rng.random(n_points), rng.random(n_points)
    s = np.sqrt(r1)
    a, b, c = tri[faces, 0], tri[faces, 1], tri[faces, 2]
    pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return pts.astype(np.float32)


def load_object(
    models_dir: Path,
    obj_id: int,
    info: Mapping[str, Any],
    n_points: int = 1000,
    seed: int = 0,
    name: str | None = None,
) -> ObjectInfo:
    """One object with its mesh: unit checks, sampled points (seed + obj_id) and vertices."""
    base = ObjectInfo.from_model_info(obj_id, info, name=name)  # validates models_info fields
    path = mesh_path(models_dir, obj_id)
    mesh = load_mesh(path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    check_mesh_diameter(vertices, base.diameter, path)
    points = sample_surface_points(mesh, n_points, seed + obj_id) if n_points > 0 else None
    return replace(base, points=points, vertices=vertices, hull_points=hull_points(vertices), mesh_path=path)


class ObjectRegistry:
    """Objects ordered by obj_id; class index i <-> the i-th smallest obj_id."""

    def __init__(self, objects: Iterable[ObjectInfo]) -> None:
        by_id: dict[int, ObjectInfo] = {}
        for obj in objects:
            if obj.obj_id in by_id:
                raise ValueError(f"duplicate obj_id {obj.obj_id} in object registry")
            by_id[obj.obj_id] = obj
        self._objects = {k: by_id[k] for k in sorted(by_id)}
        self._index = {k: i for i, k in enumerate(self._objects)}

    @classmethod
    def from_models_dir(
        cls,
        models_dir: Path | str,
        n_points: int = 1000,
        seed: int = 0,
        names: Mapping[int, str] | None = None,
        load_meshes: bool = True,
    ) -> ObjectRegistry:
        """Read models_info.json and (load_meshes) every obj_{id:06d}.ply of a BOP models folder."""
        models_dir = Path(models_dir)
        infos = load_models_info(models_dir)
        names = names or {}
        if load_meshes:
            return cls(
                load_object(models_dir, i, info, n_points, seed, names.get(i)) for i, info in infos.items()
            )
        return cls(ObjectInfo.from_model_info(i, info, name=names.get(i)) for i, info in infos.items())

    @classmethod
    def merge(cls, *registries: ObjectRegistry) -> ObjectRegistry:
        """One registry holding the objects of all (duplicate obj_ids are an error)."""
        return cls(obj for r in registries for obj in r)

    def to_metadata(self) -> list[dict[str, Any]]:
        """JSON-serialisable list, one `ObjectInfo.to_metadata` dict per object, by obj_id."""
        return [obj.to_metadata() for obj in self]

    @classmethod
    def from_metadata(
        cls,
        metadata: Sequence[Mapping[str, Any]],
        models_dir: Path | str | None = None,
        n_points: int = 1000,
        seed: int = 0,
    ) -> ObjectRegistry:
        """Inverse of `to_metadata`; with models_dir the meshes are loaded (points, vertices)."""
        objects = [ObjectInfo.from_metadata(m) for m in metadata]
        if models_dir is None:
            return cls(objects)
        return cls(
            load_object(Path(models_dir), o.obj_id, o.model_info(), n_points, seed, o.name) for o in objects
        )

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(self._objects)

    def index(self, obj_id: int) -> int:
        """Class index 0..C-1 of obj_id."""
        try:
            return self._index[int(obj_id)]
        except (KeyError, TypeError, ValueError):
            raise UnknownObjectError(
                f"unknown obj_id {obj_id!r}; this registry holds {list(self.ids)}"
            ) from None

    def obj_id(self, index: int) -> int:
        """obj_id of class index 0..C-1."""
        if not 0 <= index < len(self._objects):
            raise IndexError(f"class index {index} out of range 0..{len(self._objects) - 1}")
        return self.ids[index]

    def __getitem__(self, obj_id: int) -> ObjectInfo:
        self.index(obj_id)
        return self._objects[int(obj_id)]

    def __contains__(self, obj_id: object) -> bool:
        return obj_id in self._objects

    def __len__(self) -> int:
        return len(self._objects)

    def __iter__(self) -> Iterator[ObjectInfo]:
        return iter(self._objects.values())

    def __repr__(self) -> str:
        return f"ObjectRegistry(ids={list(self.ids)})"
