"""Many concurrent requests (REST and gRPC) share batches, and get exactly the poses computed one by one."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from pvit6d.client import GrpcPoseClient, HttpPoseClient
from pvit6d.inference import Detection, PoseEstimator
from tests.service import images

N_REQUESTS = 24


def request(i: int) -> tuple[bytes, list[dict]]:
    rng = np.random.default_rng(100 + i)
    dets = []
    for _ in range(1 + i % 3):
        w, h = rng.uniform(20, 90, 2)
        x, y = rng.uniform(0, images.WIDTH - w), rng.uniform(0, images.HEIGHT - h)
        dets.append({"obj_id": int(rng.integers(1, 3)), "bbox": [float(x), float(y), float(w), float(h)]})
    return images.png(images.scene(10 + i)), dets


def test_concurrent_requests_are_batched_and_equal_one_by_one(server, checkpoint_dir):
    reqs = [request(i) for i in range(N_REQUESTS)]
    engine = server.app.engine
    rois0, batches0 = engine.rois_processed, engine.batches_processed

    def send(i: int) -> dict:
        image, dets = reqs[i]
        if i % 2:
            with GrpcPoseClient(server.grpc_target) as rpc:
                return rpc.estimate(image, images.CAMERA, dets)
        with HttpPoseClient(server.http_url) as http:
            return http.estimate(image, images.CAMERA, dets, encoding="json" if i % 4 == 2 else "multipart")

    with ThreadPoolExecutor(N_REQUESTS) as pool:
        answers = list(pool.map(send, range(N_REQUESTS)))

    rois = engine.rois_processed - rois0
    batches = engine.batches_processed - batches0
    assert rois == sum(len(d) for _, d in reqs)
    assert batches < rois  # RoIs of different requests shared forward passes

    est = PoseEstimator.from_checkpoint(checkpoint_dir, device="cpu", precision="fp32")
    for (image, dets), answer in zip(reqs, answers, strict=True):
        rgb = cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1].copy()
        alone, rejected = est.estimate(rgb, images.K, [Detection(d["obj_id"], tuple(d["bbox"])) for d in dets])
        assert rejected == [] and [p["detection"] for p in answer["poses"]] == [e.detection for e in alone]
        for p, e in zip(answer["poses"], alone, strict=True):
            assert p["obj_id"] == e.obj_id and p["detected_obj_id"] == e.detected_obj_id
            np.testing.assert_allclose(p["R"], e.R.reshape(-1), atol=1e-4)
            np.testing.assert_allclose(p["quaternion"], e.quaternion, atol=1e-4)
            np.testing.assert_allclose(p["t"], e.t, rtol=1e-5, atol=1e-3)  # mm; fp32 network, fp64 decoding
            np.testing.assert_allclose(p["confidence"], e.confidence, atol=1e-5)


def test_a_detection_at_several_views_counts_its_crops_in_the_batch(server):
    """The shared server batches at most 16 crops: four detections at 9 views are 36 crops, so each
    goes alone (9 + 9 > 16); at 3 views, five of them fit in one pass."""
    engine = server.app.engine
    image, _ = request(0)
    dets = [{"obj_id": 1, "bbox": [20.0 + 60 * k, 40.0, 50.0, 50.0]} for k in range(4)]
    with HttpPoseClient(server.http_url) as http:
        batches0 = engine.batches_processed
        answer = http.estimate(image, images.CAMERA, dets, views=9)
        assert len(answer["poses"]) + len(answer["rejected"]) == 4
        assert engine.batches_processed - batches0 == 4
        batches0 = engine.batches_processed
        http.estimate(image, images.CAMERA, dets + dets[:1], views=3)
        assert engine.batches_processed - batches0 == 1
