"""The table-top layout: resting poses, the camera above the plane, objects on it, the rendered plane."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from pvit6d.synth.options import InvalidSynthOptionError, make_options
from pvit6d.synth.tabletop import resting_poses, sample_tabletop_scene, table_camera

from .conftest import dataset_files, render_with_one_and_two_workers

BOX = trimesh.creation.box(extents=(100.0, 60.0, 20.0))


def test_resting_poses_of_a_box_lie_flat_on_its_faces() -> None:
    poses = resting_poses(np.asarray(BOX.vertices))
    assert poses.probabilities.sum() == pytest.approx(1.0)
    assert np.all(np.diff(poses.probabilities) <= 1e-12)  # most probable first, the upright pose last
    np.testing.assert_array_equal(poses.rotations[-1], np.eye(3))
    assert poses.probabilities[-1] == 0.0 and poses.heights[-1] == pytest.approx(10.0)
    for R in poses.rotations:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
    # A box rests on one of its faces: the origin then lies half an extent above the plane.
    assert set(np.round(poses.heights, 6)) <= {10.0, 30.0, 50.0}
    assert poses.heights[0] == pytest.approx(10.0)  # on its largest face, the most stable
    rested = np.asarray(BOX.vertices) @ poses.rotations[0].T
    assert rested[:, 2].min() == pytest.approx(-10.0)
    assert poses.footprints[0] == pytest.approx(math.hypot(50.0, 30.0))
    # Its footprint outline on the largest face is that face: 100 x 60 mm about the origin.
    assert cv2.contourArea(poses.outlines[0]) == pytest.approx(6000.0, rel=1e-5)
    half_sides = np.abs(poses.outlines[0]).max(axis=0)
    np.testing.assert_allclose(sorted(half_sides), [30.0, 50.0], rtol=1e-5)
    np.testing.assert_allclose(half_sides, np.abs(rested[:, :2]).max(axis=0), rtol=1e-5)


def test_table_camera_looks_down_at_the_table_origin() -> None:
    elevation, distance = math.radians(35.0), 800.0
    R, t = table_camera(elevation, azimuth=1.1, distance=distance, roll=0.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    centre = -R.T @ t
    assert centre[2] == pytest.approx(distance * math.sin(elevation))  # above the plane
    np.testing.assert_allclose(t, [0.0, 0.0, distance], atol=1e-9)  # the origin on the optical axis
    up = R @ np.array([0.0, 0.0, 1.0])
    assert up[0] == pytest.approx(0.0, abs=1e-12) and up[1] < 0  # table up is image up (y down)
    R_rolled, _ = table_camera(elevation, 1.1, distance, roll=math.radians(20.0))
    up_rolled = R_rolled @ np.array([0.0, 0.0, 1.0])
    assert math.degrees(math.atan2(up_rolled[0], -up_rolled[1])) == pytest.approx(20.0)  # turned towards +x


def _scene(seed: int, **options):
    poses = [resting_poses(np.asarray(BOX.vertices))] * 3
    half = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.04]])
    opts = make_options(layout="tabletop", objects_per_image=(3, 3), distractors_per_image=(2, 2), **options)
    return sample_tabletop_scene(np.random.default_rng(seed), poses, [BOX.scale / 2] * 3, half, opts), half


@pytest.mark.parametrize("seed", range(8))
def test_objects_and_distractors_stand_on_the_plane_below_the_camera(seed: int) -> None:
    spec, half = _scene(seed)
    table = spec.table
    normal, origin = table.R[:, 2], table.t
    assert -normal @ origin > 0  # the camera centre (0, 0, 0) is above the plane
    assert len(spec.objects) >= 1
    feet = []
    for obj in spec.objects:
        heights = (np.asarray(BOX.vertices) @ obj.R.T + obj.t - origin) @ normal
        assert heights.min() == pytest.approx(0.0, abs=1e-6)  # resting on it, not in it
        assert obj.t[2] > 0
        feet.append(table.R.T @ (obj.t - origin))
    for i in range(len(feet)):  # footprints (at most the box's half diagonal) apart
        for j in range(i):
            assert np.linalg.norm(feet[i][:2] - feet[j][:2]) >= 0.8 * 2 * math.hypot(50.0, 30.0) - 1e-6
    for d in spec.distractors:
        height = (d.t - origin) @ normal
        assert height == pytest.approx(half[d.pool_index][2] * d.scale[2])
    for light in spec.lights:  # room lights come from above the table
        if light.kind == "directional":
            assert light.vector @ normal < 0


def _table_outlines(spec) -> list[np.ndarray]:
    """Each placed box's footprint on the table: the convex outline of its vertices in table xy."""
    origin, R_table = spec.table.t, spec.table.R
    out = []
    for obj in spec.objects:
        table_xyz = (np.asarray(BOX.vertices) @ obj.R.T + obj.t - origin) @ R_table
        out.append(cv2.convexHull(table_xyz[:, :2].astype(np.float32))[:, 0])
    return out


def test_outline_footprints_pack_objects_side_by_side_without_overlapping() -> None:
    poses = [resting_poses(np.asarray(BOX.vertices))] * 6
    half = np.array([[0.5, 0.5, 0.5]])
    nearest = {}
    for footprint in ("circle", "outline"):
        gaps = []
        for seed in range(12):
            opts = make_options(layout="tabletop", objects_per_image=(6, 6), distractors_per_image=(0, 0),
                                cluster_probability=1.0, table_upright=1.0, table_footprint=footprint)
            spec = sample_tabletop_scene(np.random.default_rng(seed), poses, [BOX.scale / 2] * 6, half, opts)
            outlines = _table_outlines(spec)
            centres = [(spec.table.R.T @ (o.t - spec.table.t))[:2] for o in spec.objects]
            for i in range(len(outlines)):
                for j in range(i):
                    if footprint == "outline":  # touching at most (circles may overlap by 1 - separation)
                        assert cv2.intersectConvexConvex(outlines[i], outlines[j])[0] <= 1.5
                    gaps.append(float(np.linalg.norm(centres[i] - centres[j])))
        nearest[footprint] = min(gaps)
    # Lying on their largest face (upright), bounding circles keep the boxes' centres 0.8 x 2 x their half
    # diagonal apart; outlines let them stand closer, as boxes side by side do.
    assert nearest["circle"] >= 0.8 * 2 * math.hypot(50.0, 30.0) - 1e-6
    assert nearest["outline"] < 0.8 * 2 * math.hypot(50.0, 30.0) - 10.0


def test_a_tight_group_of_outlines_stands_side_by_side() -> None:
    poses = [resting_poses(np.asarray(BOX.vertices))] * 6
    opts = make_options(layout="tabletop", objects_per_image=(6, 6), distractors_per_image=(0, 0),
                        cluster_probability=1.0, table_footprint="outline", table_cluster_spread=(0.0, 0.0))
    for seed in range(6):
        spec = sample_tabletop_scene(np.random.default_rng(seed), poses, [BOX.scale / 2] * 6, np.ones((1, 3)), opts)
        outlines = _table_outlines(spec)
        assert len(outlines) == 6  # sliding always finds room
        for i, outline in enumerate(outlines):
            others = [o for j, o in enumerate(outlines) if j != i]
            assert all(cv2.intersectConvexConvex(outline, o)[0] <= 1.5 for o in others)
            centre = outline.mean(axis=0)
            grown = (centre + 1.2 * (outline - centre)).astype(np.float32)  # 6 to 10 mm wider each side
            assert any(cv2.intersectConvexConvex(grown, o)[0] > 1.5 for o in others)  # it touches a neighbour


def test_upright_objects_keep_their_model_z_along_the_table_normal() -> None:
    for seed in range(5):
        spec, _ = _scene(seed, table_upright=1.0)
        for obj in spec.objects:
            np.testing.assert_allclose(obj.R[:, 2], spec.table.R[:, 2], atol=1e-9)
        mixed, _ = _scene(seed, table_upright=0.0)
        assert len(mixed.objects) >= 1


def test_camera_elevation_and_roll_follow_the_options() -> None:
    for seed in range(10):
        spec, _ = _scene(seed, table_elevation_deg=(40.0, 50.0), table_roll_deg=(-5.0, 5.0))
        normal = spec.table.R[:, 2]
        look = np.array([0.0, 0.0, 1.0])
        assert 40.0 - 1e-9 <= math.degrees(math.asin(-normal @ look)) <= 50.0 + 1e-9
        assert abs(math.degrees(math.atan2(normal[0], -normal[1]))) <= 5.0 + 1e-9


def test_bad_layout_options_are_refused() -> None:
    with pytest.raises(InvalidSynthOptionError, match="layout"):
        make_options(layout="stacked")
    with pytest.raises(InvalidSynthOptionError, match="table_elevation_deg"):
        make_options(table_elevation_deg=(-10.0, 40.0))
    with pytest.raises(InvalidSynthOptionError, match="table_upright"):
        make_options(table_upright=1.5)
    with pytest.raises(InvalidSynthOptionError, match="table_footprint"):
        make_options(table_footprint="square")
    with pytest.raises(InvalidSynthOptionError, match="table_cluster_spread"):
        make_options(table_cluster_spread=(-0.1, 10.0))
    with pytest.raises(InvalidSynthOptionError, match="table_tile_mm"):
        make_options(table_tile_mm=(0.0, 100.0))


@pytest.mark.render
def test_rendered_table_top_scenes_are_deterministic_and_the_plane_is_no_object(
    demo_models_dir: Path, tmp_path: Path
) -> None:
    options = {"layout": "tabletop", "objects_per_image": (2, 4), "table_elevation_deg": (50.0, 80.0)}
    roots = render_with_one_and_two_workers(demo_models_dir, tmp_path, seed=5, **options)
    assert dataset_files(roots[0]) == dataset_files(roots[1])
    info = json.loads((roots[0] / "synth_test.json").read_text())
    assert info["options"]["layout"] == "tabletop"
    gt_info = json.loads((roots[0] / "test" / "000000" / "scene_gt_info.json").read_text())
    gt = json.loads((roots[0] / "test" / "000000" / "scene_gt.json").read_text())
    assert sum(len(v) for v in gt.values()) >= 3
    for entries in gt_info.values():
        for e in entries:
            # The plane under every object hides none of it: fractions come from the objects alone.
            assert 0.0 <= e["visib_fract"] <= 1.0 and e["px_count_all"] > 0


@pytest.mark.render
def test_the_plane_fills_the_view_and_objects_cast_shadows_on_it(tmp_path: Path) -> None:
    from pvit6d.synth.camera_setup import LMO_CAMERA
    from pvit6d.synth.mesh_loading import load_models
    from pvit6d.synth.renderer import SceneRenderer
    from pvit6d.synth.scene_sampling import Light, ObjectPlacement, SceneSpec, TablePlacement

    from .conftest import write_mesh_model

    models = load_models([write_mesh_model(tmp_path / "cube", 1, trimesh.creation.box(extents=(60.0,) * 3))])
    R_ct, t_ct = table_camera(math.radians(80.0), 0.0, 700.0, 0.0)
    cube = ObjectPlacement(0, 0, R_ct, R_ct @ np.array([0.0, 0.0, 30.0]) + t_ct, np.ones(3), 0.0, 0.8)
    table = TablePlacement(R_ct, t_ct, 4000.0, np.ones(3))
    texture = np.full((64, 64, 3), 180, np.uint8)
    travel = R_ct @ (np.array([1.0, 0.0, -1.0]) / math.sqrt(2.0))  # down and towards +x of the table
    lights = (Light("directional", travel, np.ones(3), 3.0),)
    renderer = SceneRenderer(models, [], LMO_CAMERA.width, LMO_CAMERA.height)
    try:
        bare = renderer.render(SceneSpec(LMO_CAMERA, (), (), lights, np.full(3, 0.3), table), texture)
        out = renderer.render(SceneSpec(LMO_CAMERA, (cube,), (), lights, np.full(3, 0.3), table), texture)
        floating = renderer.render(SceneSpec(LMO_CAMERA, (cube,), (), lights, np.full(3, 0.3)))
    finally:
        renderer.close()
    assert np.all(bare.rgba[..., 3] == 255) and np.all(bare.instances == -1)  # the plane everywhere, no object
    np.testing.assert_array_equal(out.instances, floating.instances)  # the plane changes no object pixel
    assert out.silhouettes == floating.silhouettes

    def grey_at(image: np.ndarray, x_table: float) -> float:
        u, v, w = LMO_CAMERA.K @ (R_ct @ np.array([x_table, 0.0, 0.0]) + t_ct)
        return float(image[round(v / w), round(u / w), :3].astype(float).mean())

    # The cube's shadow falls on the plane beyond it along the light (x from 30 to 90 mm), not before it.
    assert grey_at(out.rgba, 60.0) < grey_at(bare.rgba, 60.0) - 20
    assert abs(grey_at(out.rgba, -70.0) - grey_at(bare.rgba, -70.0)) <= 3
