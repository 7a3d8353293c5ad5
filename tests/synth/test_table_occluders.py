"""Mesh occluders: copies of the object meshes standing on the table in front of the objects, never annotated."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pvit6d.synth.options import InvalidSynthOptionError, make_options
from pvit6d.synth.tabletop import resting_poses, sample_tabletop_scene, table_camera

from .conftest import dataset_files, render_with_one_and_two_workers

BOX = trimesh.creation.box(extents=(100.0, 60.0, 20.0))
TALL = trimesh.creation.box(extents=(40.0, 40.0, 160.0))


def _scene(seed: int, **options):
    meshes = [BOX, TALL, BOX]
    poses = [resting_poses(np.asarray(m.vertices)) for m in meshes]
    radii = [float(np.linalg.norm(m.vertices, axis=1).max()) for m in meshes]
    half = np.array([[0.5, 0.5, 0.5]])
    opts = make_options(layout="tabletop", objects_per_image=(2, 2), distractors_per_image=(1, 1),
                        cluster_probability=0.0, **options)
    spec = sample_tabletop_scene(np.random.default_rng(seed), poses, radii, half, opts)
    return spec, meshes, radii


def _table_xyz(spec, points_cam: np.ndarray) -> np.ndarray:
    return (points_cam - spec.table.t) @ spec.table.R


@pytest.mark.parametrize("seed", range(6))
def test_occluders_rest_on_the_table_between_the_camera_and_an_object(seed: int) -> None:
    spec, meshes, radii = _scene(seed, occluders_per_image=(2, 2), occluder_size=(0.8, 1.2))
    assert 1 <= len(spec.occluders) <= 2
    camera_xy = _table_xyz(spec, np.zeros(3))[:2]
    object_xy = [_table_xyz(spec, o.t)[:2] for o in spec.objects]
    models = [p.pool_index for p in spec.occluders]
    assert len(set(models)) == len(models)  # at most one copy of each model
    for p in spec.occluders:
        vertices = np.asarray(meshes[p.pool_index].vertices) * p.scale
        feet = _table_xyz(spec, vertices @ p.R.T + p.t)
        assert feet[:, 2].min() == pytest.approx(0.0, abs=1e-6)  # standing on the table, not in it or above it
        xy = _table_xyz(spec, p.t)[:2]
        # In front of some object: nearer the camera's foot on the table than that object, and beside it (at most
        # TARGET_GAP's 1.2 of their radii towards the camera and 0.8 aside; the radii bound the footprints).
        assert any(
            np.linalg.norm(camera_xy - xy) < np.linalg.norm(camera_xy - q)
            and np.linalg.norm(xy - q)
            <= math.hypot(1.2, 0.8) * (radii[o.model_index] + radii[p.pool_index] * p.scale[0])
            for o, q in zip(spec.objects, object_xy, strict=True)
        )
        # Sized against an object: the occluder's diameter is 0.8 to 1.2 times one object's.
        size = 2 * radii[p.pool_index] * p.scale[0]
        assert any(0.8 - 1e-9 <= size / (2 * radii[o.model_index]) <= 1.2 + 1e-9 for o in spec.objects)


def test_without_occluders_the_scenes_are_drawn_as_before() -> None:
    # No occluder option, no extra random draws: the scene equals the one drawn with the option at (0, 0).
    plain, _, _ = _scene(3)
    zero, _, _ = _scene(3, occluders_per_image=(0, 0), occluder_size=(2.0, 3.0))
    with_occluders, _, _ = _scene(3, occluders_per_image=(1, 1))
    assert plain.occluders == () and zero.occluders == ()
    for a, b in zip(plain.objects, zero.objects, strict=True):
        np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(plain.distractors[0].t, zero.distractors[0].t)
    for a, b in zip(plain.objects, with_occluders.objects, strict=True):  # objects are drawn first
        np.testing.assert_array_equal(a.t, b.t)


def test_bad_occluder_options_are_refused() -> None:
    with pytest.raises(InvalidSynthOptionError, match=r"occluders_per_image .* needs layout 'tabletop'"):
        make_options(occluders_per_image=(1, 2))
    with pytest.raises(InvalidSynthOptionError, match="occluder_size"):
        make_options(layout="tabletop", occluder_size=(0.0, 1.0))
    with pytest.raises(InvalidSynthOptionError, match="occluders_per_image"):
        make_options(layout="tabletop", occluders_per_image=(3, 1))


@pytest.mark.render
def test_an_occluder_hides_the_object_behind_it_and_is_not_annotated(tmp_path: Path) -> None:
    from pvit6d.synth.camera_setup import LMO_CAMERA
    from pvit6d.synth.mesh_loading import load_models
    from pvit6d.synth.renderer import SceneRenderer
    from pvit6d.synth.scene_sampling import DistractorPlacement, Light, ObjectPlacement, SceneSpec, TablePlacement
    from pvit6d.synth.table_occluders import occluder_shapes

    from .conftest import write_mesh_model

    folder = write_mesh_model(tmp_path / "models", 1, trimesh.creation.box(extents=(60.0,) * 3), (200, 60, 40))
    write_mesh_model(folder, 2, trimesh.creation.box(extents=(60.0,) * 3), (40, 60, 200))
    models = load_models([folder])
    R_ct, t_ct = table_camera(math.radians(30.0), 0.0, 700.0, 0.0)
    camera_xy = (-R_ct.T @ t_ct)[:2]
    towards = camera_xy / np.linalg.norm(camera_xy)
    cube = ObjectPlacement(0, 0, R_ct, R_ct @ np.array([0.0, 0.0, 30.0]) + t_ct, np.ones(3), 0.0, 0.8)
    in_front = np.append(towards * 70.0, 30.0)
    occluder = DistractorPlacement(1, R_ct, R_ct @ in_front + t_ct, np.ones(3), np.ones(3), 0.0, 0.8)
    table = TablePlacement(R_ct, t_ct, 4000.0, np.ones(3))
    texture = np.full((64, 64, 3), 180, np.uint8)
    lights = (Light("directional", R_ct @ np.array([0.0, 0.0, -1.0]), np.ones(3), 3.0),)
    renderer = SceneRenderer(models, [], LMO_CAMERA.width, LMO_CAMERA.height, occluders=occluder_shapes(models))
    try:
        bare = renderer.render(SceneSpec(LMO_CAMERA, (cube,), (), lights, np.full(3, 0.3), table), texture)
        hidden = renderer.render(
            SceneSpec(LMO_CAMERA, (cube,), (), lights, np.full(3, 0.3), table, (occluder,)), texture
        )
        with pytest.raises(ValueError, match="occluder meshes"):
            bad = DistractorPlacement(2, R_ct, occluder.t, np.ones(3), np.ones(3), 0.0, 0.8)
            renderer.render(SceneSpec(LMO_CAMERA, (cube,), (), lights, np.full(3, 0.3), table, (bad,)), texture)
    finally:
        renderer.close()
    seen_bare, seen_hidden = (int((r.instances == 0).sum()) for r in (bare, hidden))
    assert 0 < seen_hidden < 0.9 * seen_bare  # the cube behind it loses part of its pixels
    assert set(np.unique(hidden.instances)) == {-1, 0}  # the occluder is no object
    blue = hidden.rgba[..., 2].astype(int) - hidden.rgba[..., 0].astype(int)
    assert (blue > 60).sum() > 500  # drawn in its own (blue) colours


@pytest.mark.render
def test_rendered_scenes_with_occluders_are_deterministic(demo_models_dir: Path, tmp_path: Path) -> None:
    options = {"layout": "tabletop", "objects_per_image": (3, 4), "occluders_per_image": (2, 3)}
    roots = render_with_one_and_two_workers(demo_models_dir, tmp_path, seed=7, **options)
    assert dataset_files(roots[0]) == dataset_files(roots[1])
    info = json.loads((roots[0] / "synth_test.json").read_text())
    assert info["options"]["occluders_per_image"] == [2, 3]
