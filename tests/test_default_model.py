"""The bundled default model (pvit6d/weights/default/): it ships with the package, loads with its
checksum, carries the objects it was trained for, and on real LM-O images gives poses in the right
units and frame (depth of the right order from the ground-truth boxes). Its accuracy is measured by
`pvit6d evaluate` and reported in the README, not asserted here."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvit6d.data.bop import load_targets
from pvit6d.evaluation.scoring import load_ground_truth
from pvit6d.inference import DEFAULT_CHECKPOINT, Detection, PoseEstimator
from pvit6d.objects import ObjectRegistry

LMO_IDS = [1, 5, 6, 8, 9, 10, 11, 12]
DEMO_IDS = [101, 102, 103, 104, 105]


@pytest.fixture(scope="module")
def estimator() -> PoseEstimator:
    return PoseEstimator.from_checkpoint(None, device="cpu", precision="fp32")


def test_the_bundled_model_is_packaged_and_small():
    files = sorted(p.name for p in Path(DEFAULT_CHECKPOINT).iterdir())
    assert files == ["calibration.json", "model.json", "model.safetensors"]
    assert sum(p.stat().st_size for p in Path(DEFAULT_CHECKPOINT).iterdir()) < 50 * 2**20
    sidecar = json.loads((Path(DEFAULT_CHECKPOINT) / "model.json").read_text())
    assert sidecar["model"]["variant"] == "lite0" and sidecar["model"]["abs_pos"] is True


def test_it_ships_calibrated_on_renderings_at_0_9_and_0_75(estimator):
    calibration = estimator.calibration
    assert calibration is not None and calibration.precisions == (0.9, 0.75)
    for precision in calibration.precisions:
        cal = calibration.get(precision)
        assert set(cal.objects) == set(LMO_IDS + DEMO_IDS)
        assert cal.dataset["name"] == "calib_lmo+calib_demo"  # renderings, never the LM-O test images
        for entry in cal.objects.values():
            assert entry.threshold is None or entry.precision_lower >= precision


def test_it_knows_the_lmo_objects_and_the_demo_parts(estimator, lmo_dir):
    assert list(estimator.objects.ids) == LMO_IDS + DEMO_IDS
    lmo = ObjectRegistry.from_models_dir(lmo_dir / "models", load_meshes=False)
    for obj_id in LMO_IDS:
        assert estimator.objects[obj_id].diameter == pytest.approx(lmo[obj_id].diameter)
        assert estimator.objects[obj_id].symmetric == lmo[obj_id].symmetric


def test_its_hull_points_are_those_of_the_meshes(estimator, lmo_dir, tmp_path):
    """The box fit's points in model.json (added after training, TRAINING.md) are computed from the
    LM-O meshes and the project's demo parts, to the 0.01 mm the sidecar keeps."""
    from pvit6d.synth.demo_objects import write_demo_objects

    meshes = ObjectRegistry.merge(
        ObjectRegistry.from_models_dir(lmo_dir / "models", n_points=0),
        ObjectRegistry.from_models_dir(write_demo_objects(tmp_path / "demo"), n_points=0),
    )
    for obj in estimator.objects:
        assert obj.hull_points is not None, obj.obj_id
        np.testing.assert_allclose(obj.hull_points, meshes[obj.obj_id].hull_points, atol=0.005 + 1e-9)
    assert estimator.model_info["box_fit"]["objects_without_hull"] == []


def test_depths_on_real_lmo_images_are_of_the_right_order(estimator, lmo_dir):
    """Millimetres, camera frame, SIZP decoding with the image's own K: from the ground-truth visible
    boxes the predicted depth is within a factor 1.5 of the true one for most objects (a unit or
    focal-length slip would be off by 10x or more)."""
    targets = load_targets(lmo_dir)
    images = sorted({(t.scene_id, t.im_id) for t in targets})[:6]
    scenes = load_ground_truth(lmo_dir, [t for t in targets if (t.scene_id, t.im_id) in images])
    ratios = []
    for scene_id, im_id in images:
        scene = scenes[scene_id]
        image = cv2.cvtColor(cv2.imread(str(scene.rgb_path(im_id))), cv2.COLOR_BGR2RGB)
        gts = [(g, i) for g, i in zip(scene.gt[im_id], scene.gt_info[im_id], strict=True)
               if g.obj_id in LMO_IDS and i.visib_fract > 0.3]
        dets = [Detection(g.obj_id, tuple(float(v) for v in i.bbox_visib)) for g, i in gts]
        poses, rejected = estimator.estimate(image, scene.cameras[im_id].K, dets)
        assert rejected == [] and len(poses) == len(dets)
        for pose in poses:
            g = gts[pose.detection][0]
            assert np.isfinite(pose.t).all() and pose.t[2] > 0
            assert np.allclose(pose.R @ pose.R.T, np.eye(3), atol=1e-4)
            ratios.append(pose.t[2] / g.t[2])
    ratios = np.array(ratios)
    assert len(ratios) >= 20
    assert np.mean((ratios > 1 / 1.5) & (ratios < 1.5)) >= 0.8, np.round(ratios, 2)
