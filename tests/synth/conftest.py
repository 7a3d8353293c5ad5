"""Fixtures of the synth tests: the demo parts and tiny hand-made model folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pvit6d.objects import mesh_diameter
from pvit6d.synth.demo_objects import write_demo_objects
from pvit6d.synth.ply_writer import write_ply


@pytest.fixture(scope="session")
def demo_models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The five demo parts (101..105) written once per test session."""
    return write_demo_objects(tmp_path_factory.mktemp("demo_models"))


def dataset_files(root: Path) -> dict[str, bytes]:
    """Every file under a rendered dataset folder, by its path relative to it."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def render_with_one_and_two_workers(models_dir: Path, out: Path, seed: int, **options) -> list[Path]:
    """The same 3-image test split rendered in one process (out/one) and with two workers (out/two)."""
    from pvit6d.synth.generate import generate_dataset

    return [
        generate_dataset([models_dir], out / name, images=3, split="test", seed=seed, workers=workers,
                         progress=False, **options)
        for name, workers in (("one", 1), ("two", 2))
    ]


def write_mesh_model(folder: Path, obj_id: int, mesh: trimesh.Trimesh, colour=(200, 60, 40), **info) -> Path:
    """Write `mesh` (mm) as obj_<id>.ply into `folder` and add it to models_info.json there."""
    folder.mkdir(parents=True, exist_ok=True)
    vertices = np.asarray(mesh.vertices)
    colours = np.tile(np.array([*colour, 255], np.uint8), (len(vertices), 1))
    write_ply(folder / f"obj_{obj_id:06d}.ply", vertices, mesh.vertex_normals, colours, mesh.faces)
    path = folder / "models_info.json"
    infos = json.loads(path.read_text()) if path.is_file() else {}
    lo, hi = vertices.min(0), vertices.max(0)
    entry = {"diameter": mesh_diameter(vertices) if "diameter" not in info else info.pop("diameter")}
    entry.update({f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")})
    entry.update({f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")})
    entry.update(info)
    infos[str(obj_id)] = entry
    path.write_text(json.dumps(infos))
    return folder


@pytest.fixture
def box_model_dir(tmp_path: Path) -> Path:
    """Two flat squares facing +z: object 1 is 100 x 100 x 2 mm, object 2 is 150 x 150 x 2 mm."""
    folder = tmp_path / "boxes"
    write_mesh_model(folder, 1, trimesh.creation.box(extents=(100.0, 100.0, 2.0)), diameter=141.435)
    write_mesh_model(folder, 2, trimesh.creation.box(extents=(150.0, 150.0, 2.0)), (40, 200, 60), diameter=212.142)
    return folder
