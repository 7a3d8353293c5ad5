"""Object registry: models_info.json + PLY meshes, unit checks, sampled points, metadata."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pvit6d.geometry.camera import project
from pvit6d.objects import (
    HULL_DIRECTIONS,
    ModelsInfoError,
    ObjectInfo,
    ObjectRegistry,
    ObjectUnitsError,
    UnknownObjectError,
    hull_points,
)
from tests.data.synthetic_bop import OBJ_EXTENTS, write_models


@pytest.fixture(scope="module")
def lmo_registry(lmo_dir):
    return ObjectRegistry.from_models_dir(lmo_dir / "models", n_points=500, seed=0)


def test_lmo_registry_matches_models_info(lmo_dir, lmo_registry):
    info = json.loads((lmo_dir / "models" / "models_info.json").read_text())
    assert lmo_registry.ids == tuple(sorted(int(k) for k in info))
    assert len(lmo_registry) == 8
    for k, obj in enumerate(lmo_registry):
        e = info[str(obj.obj_id)]
        assert lmo_registry.index(obj.obj_id) == k and lmo_registry.obj_id(k) == obj.obj_id
        assert obj.diameter == e["diameter"]
        np.testing.assert_array_equal(obj.extent, [e["size_x"], e["size_y"], e["size_z"]])
        np.testing.assert_array_equal(obj.box_min, [e["min_x"], e["min_y"], e["min_z"]])
        assert obj.symmetric == ("symmetries_discrete" in e)
        assert len(obj.sym_R) == (2 if obj.symmetric else 1)
        # the box of models_info.json bounds the mesh vertices
        lo, hi = obj.vertices.min(0), obj.vertices.max(0)
        np.testing.assert_allclose(lo, obj.box_min, atol=1e-3)
        np.testing.assert_allclose(hi, obj.box_min + obj.extent, atol=1e-3)
        assert obj.points.shape == (500, 3) and obj.points.dtype == np.float32
        assert np.all(obj.points >= lo - 1e-3) and np.all(obj.points <= hi + 1e-3)
    assert {o.obj_id for o in lmo_registry if o.symmetric} == {10, 11}


def test_object_info_is_immutable(lmo_registry):
    obj = lmo_registry[1]
    with pytest.raises(dataclasses.FrozenInstanceError):
        obj.diameter = 1.0
    for arr in (obj.extent, obj.box_min, obj.sym_R, obj.points, obj.vertices):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 0


def test_box_corners_order(lmo_registry):
    obj = lmo_registry[5]
    c = obj.box_corners
    assert c.shape == (8, 3)
    np.testing.assert_allclose(c[0], obj.box_min)
    np.testing.assert_allclose(c[7], obj.box_min + obj.extent)
    np.testing.assert_allclose(c[4] - c[0], [obj.extent[0], 0, 0])  # i = 4 bx + 2 by + bz
    np.testing.assert_allclose(c[2] - c[0], [0, obj.extent[1], 0])
    np.testing.assert_allclose(c[1] - c[0], [0, 0, obj.extent[2]])


def test_unknown_object_is_a_key_error_with_a_clear_message(lmo_registry):
    with pytest.raises(UnknownObjectError, match=r"unknown obj_id 3; this registry holds \[1, 5"):
        lmo_registry.index(3)
    with pytest.raises(KeyError):
        lmo_registry[99]
    assert 3 not in lmo_registry and 5 in lmo_registry


def test_points_are_on_the_surface_and_deterministic(tmp_path):
    write_models(tmp_path)
    a = ObjectRegistry.from_models_dir(tmp_path, n_points=300, seed=7)
    b = ObjectRegistry.from_models_dir(tmp_path, n_points=300, seed=7)
    c = ObjectRegistry.from_models_dir(tmp_path, n_points=300, seed=8)
    for obj_id, extent in OBJ_EXTENTS.items():
        p = a[obj_id].points
        np.testing.assert_array_equal(p, b[obj_id].points)
        assert not np.array_equal(p, c[obj_id].points)
        # on the surface of the centred box: the largest normalised coordinate is 1
        np.testing.assert_allclose(np.abs(p / (np.asarray(extent) / 2)).max(1), 1.0, atol=1e-5)
        # uniform over the area: the share on the two largest faces matches their share of the area
        x, y, z = extent
        areas = {0: y * z, 1: x * z, 2: x * y}
        face_axis = np.argmax(np.abs(p / (np.asarray(extent) / 2)), axis=1)
        share = np.mean(face_axis == 2)
        assert abs(share - areas[2] / sum(areas.values())) < 0.08


def test_metadata_round_trip_is_json_serialisable(tmp_path, lmo_dir, lmo_registry):
    meta = json.loads(json.dumps(lmo_registry.to_metadata()))
    assert [m["id"] for m in meta] == list(lmo_registry.ids)
    assert set(meta[0]) == {
        "id",
        "name",
        "diameter",
        "extent",
        "box_min",
        "symmetries_discrete",
        "symmetries_continuous",
        "hull_points",
    }
    back = ObjectRegistry.from_metadata(meta)
    for a, b in zip(lmo_registry, back, strict=True):
        assert (a.obj_id, a.name, a.diameter, a.symmetric) == (b.obj_id, b.name, b.diameter, b.symmetric)
        np.testing.assert_array_equal(a.extent, b.extent)
        np.testing.assert_array_equal(a.sym_R, b.sym_R)
        np.testing.assert_array_equal(a.sym_t, b.sym_t)
        assert b.points is None and b.vertices is None
        np.testing.assert_allclose(b.hull_points, a.hull_points, atol=0.005)  # rounded to 0.01 mm
    without_meshes = ObjectRegistry.from_models_dir(lmo_dir / "models", load_meshes=False)
    assert "hull_points" not in without_meshes.to_metadata()[0]
    write_models(tmp_path)
    small = ObjectRegistry.from_models_dir(tmp_path, n_points=50)
    again = ObjectRegistry.from_metadata(small.to_metadata(), models_dir=tmp_path, n_points=50)
    np.testing.assert_array_equal(small[2].points, again[2].points)


def test_continuous_symmetry_metadata_round_trip():
    info = {
        "diameter": 50.0,
        "min_x": -1,
        "min_y": -1,
        "min_z": -1,
        "size_x": 2,
        "size_y": 2,
        "size_z": 40,
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    obj = ObjectInfo.from_model_info(4, info, name="can")
    assert obj.symmetric and len(obj.sym_R) == 315
    back = ObjectInfo.from_metadata(json.loads(json.dumps(obj.to_metadata())))
    np.testing.assert_array_equal(back.sym_R, obj.sym_R)
    assert back.name == "can"


def test_merge_and_duplicates(tmp_path, lmo_registry):
    write_models(tmp_path)
    mine = ObjectRegistry.from_models_dir(tmp_path, n_points=10)
    shifted = ObjectRegistry(ObjectInfo.from_model_info(o.obj_id + 100, o.model_info()) for o in mine)
    merged = ObjectRegistry.merge(mine, shifted)
    assert merged.ids == (1, 2, 101, 102)
    assert merged.index(101) == 2
    with pytest.raises(ValueError, match="duplicate obj_id 1"):
        ObjectRegistry.merge(mine, lmo_registry)


def test_mesh_and_info_in_metres_is_an_error(tmp_path):
    write_models(tmp_path, scale=0.001, info_scale=0.001)
    with pytest.raises(ObjectUnitsError, match=r"under 1.0 mm.*metres"):
        ObjectRegistry.from_models_dir(tmp_path)


def test_mesh_in_metres_with_info_in_mm_is_an_error(tmp_path):
    write_models(tmp_path, scale=0.001)
    with pytest.raises(ObjectUnitsError, match=r"obj_000001.ply.*metres"):
        ObjectRegistry.from_models_dir(tmp_path)


def test_mesh_diameter_disagreeing_with_models_info_is_an_error(tmp_path):
    write_models(tmp_path, scale=1.2)
    with pytest.raises(ObjectUnitsError, match=r"disagrees with models_info.json.*ratio 1.2"):
        ObjectRegistry.from_models_dir(tmp_path)


def test_huge_diameter_is_an_error(tmp_path):
    write_models(tmp_path, scale=1000.0, info_scale=1000.0)
    with pytest.raises(ObjectUnitsError, match="over 10 m"):
        ObjectRegistry.from_models_dir(tmp_path)


def test_missing_files_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "models_info.json")):
        ObjectRegistry.from_models_dir(tmp_path)
    write_models(tmp_path)
    (tmp_path / "obj_000002.ply").unlink()
    with pytest.raises(FileNotFoundError, match=r"obj_000002\.ply"):
        ObjectRegistry.from_models_dir(tmp_path)
    # without meshes only models_info.json is needed
    assert ObjectRegistry.from_models_dir(tmp_path, load_meshes=False).ids == (1, 2)


def test_malformed_models_info(tmp_path):
    write_models(tmp_path)
    info = json.loads((tmp_path / "models_info.json").read_text())
    del info["1"]["size_y"]
    (tmp_path / "models_info.json").write_text(json.dumps(info))
    with pytest.raises(ModelsInfoError, match="object 1 lacks field 'size_y'"):
        ObjectRegistry.from_models_dir(tmp_path)
    (tmp_path / "models_info.json").write_text("{not json")
    with pytest.raises(ModelsInfoError, match="not valid JSON"):
        ObjectRegistry.from_models_dir(tmp_path)


def _projected_box(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    uv = project(points @ R.T + t, np.diag([572.0, 572.0, 1.0]))
    return np.concatenate([uv.min(0), uv.max(0)])


def test_hull_points_bound_the_projection_of_the_whole_mesh(lmo_registry):
    """The box fit projects hull_points instead of the mesh: for random poses at LM-O distances the
    projected box of those points is inside the mesh's and within 1.5 % of its size."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for obj in lmo_registry:
        assert obj.hull_points is not None and 8 <= len(obj.hull_points) <= HULL_DIRECTIONS
        for R in Rotation.random(20, random_state=rng).as_matrix():
            t = np.array([rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(400, 1200)])
            mesh_box, hull_box = _projected_box(obj.vertices, R, t), _projected_box(obj.hull_points, R, t)
            assert np.all(hull_box[:2] >= mesh_box[:2] - 1e-9) and np.all(hull_box[2:] <= mesh_box[2:] + 1e-9)
            size = (mesh_box[2:] - mesh_box[:2]).max()
            assert np.abs(hull_box - mesh_box).max() < 0.015 * size, obj.obj_id


def test_the_hull_points_of_a_box_are_its_corners():
    corners = ObjectInfo.from_model_info(1, {"diameter": 10, "min_x": -3, "min_y": -2, "min_z": -1,
                                             "size_x": 6, "size_y": 4, "size_z": 2}).box_corners
    inner = np.random.default_rng(1).uniform(-0.9, 0.9, size=(500, 3))  # inside the box: never extreme
    points = hull_points(np.concatenate([inner, corners]))
    assert sorted(map(tuple, points)) == sorted(map(tuple, corners))
    assert len(hull_points(np.random.default_rng(2).normal(size=(5000, 3)), n_directions=16)) <= 16
