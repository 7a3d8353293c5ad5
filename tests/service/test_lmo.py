"""On LM-O test images with their ground-truth boxes, the poses served over HTTP equal those of
`pvit6d evaluate` (pvit6d.evaluation.evaluate.predict_split) for the same checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from pvit6d.client import HttpPoseClient
from pvit6d.data.bop import load_targets
from pvit6d.evaluation.evaluate import predict_split
from pvit6d.evaluation.scoring import load_ground_truth
from pvit6d.inference import PoseEstimator
from pvit6d.objects import ObjectRegistry
from tests.service.conftest import make_checkpoint, server_settings
from tests.service.server_thread import ServerThread

N_IMAGES = 4


@pytest.mark.slow
def test_lmo_poses_served_over_http_equal_those_of_evaluate(lmo_dir, tmp_path):
    registry = ObjectRegistry.from_models_dir(lmo_dir / "models", load_meshes=False)
    ckpt = make_checkpoint(tmp_path / "lmo-ckpt", registry, seed=1)
    targets = load_targets(lmo_dir)
    images = sorted({(t.scene_id, t.im_id) for t in targets})[:N_IMAGES]
    targets = [t for t in targets if (t.scene_id, t.im_id) in images]
    scenes = load_ground_truth(lmo_dir, targets)
    est = PoseEstimator.from_checkpoint(ckpt, device="cpu", precision="fp32")
    rows = predict_split(est, lmo_dir, targets, scenes)

    srv = ServerThread(server_settings(ckpt, max_detections=16, max_batch_rois=8)).start()
    try:
        with HttpPoseClient(srv.http_url) as http:
            for scene_id, im_id in images:
                scene = scenes[scene_id]
                obj_ids = {t.obj_id for t in targets if (t.scene_id, t.im_id) == (scene_id, im_id)}
                # the boxes evaluate uses: bbox_visib of each GT instance of a target object
                dets = [{"obj_id": g.obj_id, "bbox": [float(v) for v in i.bbox_visib]}
                        for g, i in zip(scene.gt[im_id], scene.gt_info[im_id], strict=True)
                        if g.obj_id in obj_ids and i.bbox_visib[2] > 0 and i.bbox_visib[3] > 0]
                served = http.estimate(scene.rgb_path(im_id), scene.cameras[im_id].K, dets, min_confidence=0.0)
                want = [r for r in rows if (r["scene_id"], r["im_id"]) == (scene_id, im_id)]
                assert len(want) >= 3 and served["rejected"] == []
                assert len(served["poses"]) == len(want)
                for p, r in zip(served["poses"], want, strict=True):
                    assert p["detected_obj_id"] == r["obj_id"]
                    assert p["detected_confidence"] == pytest.approx(float(r["score"]), abs=1e-5)
                    np.testing.assert_allclose(p["R"], np.asarray(r["R"]).reshape(-1), atol=1e-4)
                    np.testing.assert_allclose(p["t"], np.asarray(r["t"]), rtol=1e-5, atol=1e-3)
    finally:
        srv.stop()
