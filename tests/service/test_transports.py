"""End to end over real sockets: REST (multipart and JSON) and gRPC answer the same request alike."""

from __future__ import annotations

import json
import shutil
import subprocess
import time

import cv2
import grpc
import httpx
import numpy as np
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from pvit6d.inference import Detection, PoseEstimator
from service.grpc_server import server_options
from service.rest_schemas import ObjectsResponse, PosesResponse
from tests.service import images
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator

DETECTIONS = [
    {"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0], "score": 0.9},
    {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0]},
    {"obj_id": 99, "bbox": [10.0, 10.0, 20.0, 20.0]},  # unknown object
    {"obj_id": 1, "bbox": [400.0, 10.0, 30.0, 30.0]},  # outside the 320 x 240 image
    {"obj_id": 2, "bbox": [250.0, 150.0, 40.0, 80.0]},
]


def pose_arrays(answer: dict) -> dict[int, np.ndarray]:
    return {p["detection"]: np.concatenate([p["R"], p["t"], p["quaternion"], [p["confidence"]]])
            for p in answer["poses"]}


@pytest.fixture(scope="module")
def image_bytes() -> bytes:
    return images.png(images.scene(1))


def test_rest_multipart_rest_json_and_grpc_give_the_same_poses(server, image_bytes):
    with HttpPoseClient(server.http_url) as http, GrpcPoseClient(server.grpc_target) as rpc:
        answers = {
            "multipart": http.estimate(image_bytes, images.CAMERA, DETECTIONS, image_id="frame-7"),
            "json": http.estimate(image_bytes, images.CAMERA, DETECTIONS, image_id="frame-7", encoding="json"),
            "json_K": http.estimate(image_bytes, images.K, DETECTIONS, image_id="frame-7", encoding="json"),
            "grpc": rpc.estimate(image_bytes, images.CAMERA, DETECTIONS, image_id="frame-7"),
            "grpc_K": rpc.estimate(image_bytes, images.K, DETECTIONS, image_id="frame-7"),
        }
    ref = answers["multipart"]
    PosesResponse.model_validate(ref)
    assert [p["detection"] for p in ref["poses"]] == [0, 1, 4]
    assert [(r["detection"], r["reason"]) for r in ref["rejected"]] == [(2, "unknown_object"), (3, "box_outside_image")]
    assert ref["rejected"][0]["confidence"] is None and ref["rejected"][0]["obj_id"] == 99
    assert ref["image_id"] == "frame-7" and ref["model"]["variant"] == "xxs" and ref["model"]["precision"] == "fp32"
    assert set(ref["timings_ms"]) == {"decode", "preprocess", "queue", "inference", "postprocess", "total"}
    assert abs(sum(v for k, v in ref["timings_ms"].items() if k != "total") - ref["timings_ms"]["total"]) < 0.05
    for p in ref["poses"]:
        R = np.array(p["R"]).reshape(3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        np.testing.assert_allclose(p["t_m"], np.array(p["t"]) / 1000.0)
        assert abs(np.linalg.norm(p["quaternion"]) - 1.0) < 1e-6 and 0.0 <= p["confidence"] <= 1.0
    ref_poses = pose_arrays(ref)
    for name, answer in answers.items():
        assert answer["rejected"] == ref["rejected"], name
        got = pose_arrays(answer)
        assert got.keys() == ref_poses.keys(), name
        for k in ref_poses:
            np.testing.assert_allclose(got[k], ref_poses[k], atol=1e-4, err_msg=name)
        assert {p["detection"]: p["obj_id"] for p in answer["poses"]} == {p["detection"]: p["obj_id"]
                                                                          for p in ref["poses"]}


def test_served_poses_equal_the_estimator_run_directly(server, checkpoint_dir, image_bytes):
    est = PoseEstimator.from_checkpoint(checkpoint_dir, device="cpu", precision="fp32")
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(image_bytes, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    direct, rejected = est.estimate(rgb, images.K, [Detection(d["obj_id"], tuple(d["bbox"]), d.get("score"))
                                                    for d in DETECTIONS])
    with HttpPoseClient(server.http_url) as http:
        served = http.estimate(image_bytes, images.CAMERA, DETECTIONS)
    got = pose_arrays(served)
    assert sorted(got) == [e.detection for e in direct]
    for e in direct:
        want = np.concatenate([e.R.reshape(-1), e.t, e.quaternion, [e.confidence]])
        np.testing.assert_allclose(got[e.detection], want, atol=1e-4)
    assert [(r.detection, r.reason) for r in rejected] == [(r["detection"], r["reason"]) for r in served["rejected"]]


def test_a_request_may_choose_its_views_and_box_fit(server, checkpoint_dir, image_bytes):
    """views and box_fit of a request reach the estimator's prepare over REST (both encodings) and gRPC,
    unset ones as None (the estimator's defaults); the served poses equal the estimator's run directly
    with those options."""
    stub = StubEstimator()
    srv = ServerThread(server_settings(checkpoint_dir), load=lambda: stub).start()
    try:
        with HttpPoseClient(srv.http_url) as http, GrpcPoseClient(srv.grpc_target) as rpc:
            for call in (lambda **kw: http.estimate(image_bytes, images.CAMERA, DETECTIONS, **kw),
                         lambda **kw: http.estimate(image_bytes, images.CAMERA, DETECTIONS, encoding="json", **kw),
                         lambda **kw: rpc.estimate(image_bytes, images.CAMERA, DETECTIONS, **kw)):
                call(views=3, box_fit=False)
                assert stub.last_options == {"views": 3, "box_fit": False}
                call(box_fit=True)
                assert stub.last_options == {"views": None, "box_fit": True}
                call()
                assert stub.last_options == {"views": None, "box_fit": None}
    finally:
        srv.stop()
    est = PoseEstimator.from_checkpoint(checkpoint_dir, device="cpu", precision="fp32")
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(image_bytes, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    dets = [Detection(d["obj_id"], tuple(d["bbox"]), d.get("score")) for d in DETECTIONS]
    direct, _ = est.estimate(rgb, images.K, dets, views=9, box_fit=False)
    with HttpPoseClient(server.http_url) as http, GrpcPoseClient(server.grpc_target) as rpc:
        answers = {"rest": http.estimate(image_bytes, images.CAMERA, DETECTIONS, views=9, box_fit=False),
                   "grpc": rpc.estimate(image_bytes, images.CAMERA, DETECTIONS, views=9, box_fit=False)}
    for name, answer in answers.items():
        got = pose_arrays(answer)
        assert sorted(got) == [e.detection for e in direct], name
        for e in direct:
            want = np.concatenate([e.R.reshape(-1), e.t, e.quaternion, [e.confidence]])
            np.testing.assert_allclose(got[e.detection], want, atol=1e-4, err_msg=name)


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_the_threshold_moves_poses_between_poses_and_rejected(server, image_bytes, transport):
    dets = [d for d in DETECTIONS if d["obj_id"] != 99 and d["bbox"][0] < 320]
    client = HttpPoseClient(server.http_url) if transport == "rest" else GrpcPoseClient(server.grpc_target)
    with client:
        everything = client.estimate(image_bytes, images.CAMERA, dets, min_confidence=0.0)
        confs = sorted(p["confidence"] for p in everything["poses"])
        assert len(confs) == 3 and everything["rejected"] == []
        cut = (confs[0] + confs[1]) / 2 if confs[0] < confs[1] else confs[0] + 1e-9
        split = client.estimate(image_bytes, images.CAMERA, dets, min_confidence=cut)
        none = client.estimate(image_bytes, images.CAMERA, dets, min_confidence=1.0)
    by_det = {p["detection"]: p for p in everything["poses"]}
    assert split["min_confidence"] == pytest.approx(cut)
    assert all(p["confidence"] >= cut for p in split["poses"])
    assert {r["detection"] for r in split["rejected"]} == {k for k, p in by_det.items() if p["confidence"] < cut}
    assert len(split["rejected"]) >= 1 and len(split["poses"]) + len(split["rejected"]) == 3
    for r in split["rejected"] + none["rejected"]:
        assert r["reason"] == "below_threshold"
        assert r["confidence"] == pytest.approx(by_det[r["detection"]]["confidence"], abs=1e-5)
        assert r["obj_id"] == by_det[r["detection"]]["obj_id"]
    assert none["poses"] == [] and len(none["rejected"]) == 3


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_render_draws_the_poses_on_the_image(server, image_bytes, transport):
    rgb = images.scene(1)
    client = HttpPoseClient(server.http_url) if transport == "rest" else GrpcPoseClient(server.grpc_target)
    dets = DETECTIONS[:2]
    with client:
        def render(threshold: float) -> bytes:
            out = client.render(image_bytes, images.CAMERA, dets, min_confidence=threshold)
            return out if isinstance(out, bytes) else out[0]

        drawn = cv2.imdecode(np.frombuffer(render(0.0), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        plain = cv2.imdecode(np.frombuffer(render(1.0), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    assert drawn.shape == rgb.shape
    np.testing.assert_array_equal(plain, rgb)  # no pose above 1.0: the image itself
    changed = np.any(drawn != rgb, axis=-1)
    assert changed.sum() > 200  # boxes, axes and labels were drawn


def test_objects_model_and_docs(server):
    with HttpPoseClient(server.http_url) as http, GrpcPoseClient(server.grpc_target) as rpc:
        objs = http.objects()
        assert rpc.objects() == objs
        model = http.model()
    ObjectsResponse.model_validate({"objects": objs})
    assert [o["obj_id"] for o in objs] == [1, 2]
    assert objs[1]["symmetric"] and not objs[0]["symmetric"]
    np.testing.assert_allclose(objs[0]["extent"], [60.0, 40.0, 20.0])
    assert model["variant"] == "xxs" and model["obj_ids"] == [1, 2] and model["serving"]["max_batch_rois"] == 16
    docs = httpx.get(server.http_url + "/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    spec = httpx.get(server.http_url + "/openapi.json").json()
    body = spec["paths"]["/v1/poses"]["post"]["requestBody"]["content"]
    assert set(body) == {"multipart/form-data", "application/json"}
    assert "PoseRequestJSON" in spec["components"]["schemas"] and "CameraIn" in spec["components"]["schemas"]
    for path in ("/v1/poses/render", "/v1/objects", "/v1/model", "/healthz/live", "/healthz/ready",
                 "/v2/health/live", "/v2/health/ready", "/metrics"):
        assert path in spec["paths"]


def test_health_endpoints_on_both_transports(server):
    for path, key in (("/healthz/live", "live"), ("/healthz/ready", "ready"), ("/v2/health/live", "live"),
                      ("/v2/health/ready", "ready")):
        r = httpx.get(server.http_url + path)
        assert r.status_code == 200 and r.json() == {"status": key}
    with GrpcPoseClient(server.grpc_target) as rpc:
        assert rpc.ready("") and rpc.ready("pvit6d.v1.PoseEstimation") and rpc.ready("liveness")


def test_stream_poses_answers_every_frame_in_order(server, image_bytes):
    with GrpcPoseClient(server.grpc_target) as rpc:
        frames = []
        for i in range(6):
            dets = DETECTIONS[: 1 + i % 3]
            frames.append(rpc.request(image_bytes, images.CAMERA, dets, image_id=f"f{i}"))
        frames[3] = rpc.request(b"", images.CAMERA, DETECTIONS[:1], image_id="bad")  # a bad frame, in-band
        answers = list(rpc.stream(frames))
        unary = rpc.estimate(image_bytes, images.CAMERA, DETECTIONS[:3])
    assert [a["sequence"] for a in answers] == list(range(6))
    assert answers[3]["error"]["code"] == "empty_image"
    for i, a in enumerate(answers):
        if i != 3:
            assert a["image_id"] == f"f{i}" and len(a["poses"]) + len(a["rejected"]) == 1 + i % 3
    ref = pose_arrays(unary)
    for k, v in pose_arrays(answers[2]).items():
        np.testing.assert_allclose(v, ref[k], atol=1e-4)


METRICS = ("pvit6d_request_duration_seconds", "pvit6d_stage_duration_seconds", "pvit6d_batch_size_rois",
           "pvit6d_queue_rois", "pvit6d_pose_confidence", "pvit6d_poses_total", "pvit6d_requests_rejected_total",
           "pvit6d_model_info", "pvit6d_rois_expired_total", "pvit6d_batch_failures_total",
           "pvit6d_engine_rois_total")


def test_metrics_are_present_and_promtool_clean(server, image_bytes):
    with HttpPoseClient(server.http_url) as http, GrpcPoseClient(server.grpc_target) as rpc:
        http.estimate(image_bytes, images.CAMERA, DETECTIONS)
        rpc.estimate(image_bytes, images.CAMERA, DETECTIONS[:2])
        with pytest.raises(PoseServiceError):
            http.estimate(b"not an image", images.CAMERA, DETECTIONS)
    resp = httpx.get(server.http_url + "/metrics")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/plain")
    text = resp.text
    for name in METRICS:
        assert f"# TYPE {name.removesuffix('_total')}" in text, name
    lines = text.splitlines()

    def value(prefix: str) -> float:
        return sum(float(line.rsplit(" ", 1)[1]) for line in lines if line.startswith(prefix))

    assert value('pvit6d_request_duration_seconds_count{outcome="ok",transport="rest"}') >= 1
    assert value('pvit6d_request_duration_seconds_count{outcome="ok",transport="grpc"}') >= 1
    assert value('pvit6d_requests_rejected_total{reason="unsupported_image_format"}') >= 1
    for code in ("overloaded", "deadline_exceeded", "not_ready", "inference_failed"):  # exist before any
        assert f'pvit6d_requests_rejected_total{{reason="{code}"}} ' in text, code
    for stage in ("decode", "preprocess", "queue", "inference", "postprocess"):
        assert value(f'pvit6d_stage_duration_seconds_count{{stage="{stage}"}}') >= 2
    buckets = {line.split('le="')[1].split('"')[0] for line in lines
               if line.startswith('pvit6d_pose_confidence_bucket{') and 'obj_id="1"' in line}
    assert buckets == {repr(round(0.05 * i, 2)) for i in range(1, 21)} | {"+Inf"}  # 0.05, 0.1, ..., 1.0
    assert value('pvit6d_poses_total{obj_id="1",outcome="accepted"}') + \
        value('pvit6d_poses_total{obj_id="2",outcome="accepted"}') >= 3
    assert 'pvit6d_model_info{' in text and 'variant="xxs"' in text
    assert value("pvit6d_batch_size_rois_count") >= 2
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool not on PATH (Debian package prometheus)")
    check = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, text=True, timeout=60)
    assert check.returncode == 0 and check.stdout.strip() == "" and check.stderr.strip() == "", check


def test_error_bodies_for_unknown_routes_are_json(server):
    r = httpx.get(server.http_url + "/v1/nothing")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = httpx.get(server.http_url + "/v1/poses")
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
    r = httpx.post(server.http_url + "/v1/poses", content=json.dumps({"x": 1}), headers={"content-type": "text/plain"})
    assert r.status_code == 400 and r.json()["error"]["code"] == "unsupported_media_type"


def test_a_robot_client_that_pings_every_second_keeps_its_connection(server):
    """An idle channel pinging every second: a default gRPC server answers GOAWAY too_many_pings after a
    few pings (the channel drops to IDLE); this one keeps the connection READY."""
    options = [("grpc.keepalive_time_ms", 1000), ("grpc.keepalive_timeout_ms", 5000),
               ("grpc.keepalive_permit_without_calls", 1), ("grpc.http2.max_pings_without_data", 0)]
    channel = grpc.insecure_channel(server.grpc_target, options=options)
    states: list[str] = []
    channel.subscribe(lambda s: states.append(s.name))
    call = channel.unary_unary("/pvit6d.v1.PoseEstimation/ListObjects")
    assert call(b"", timeout=10) is not None
    time.sleep(4.5)  # idle: only keepalive pings on the wire
    assert call(b"", timeout=10) is not None
    channel.close()
    assert states[states.index("READY"):] == ["READY"], states


def test_connections_past_their_max_age_are_told_to_reconnect_and_calls_go_on(checkpoint_dir):
    """PVIT6D_GRPC_MAX_CONNECTION_AGE_S: the server ends old connections with GOAWAY (so that clients
    spread over replicas added since); a client's channel reconnects by itself and its calls go on."""
    settings = server_settings(checkpoint_dir, grpc_max_connection_age_s=1.0, grpc_max_connection_age_grace_s=0.5)
    assert ("grpc.max_connection_age_ms", 1000) in server_options(settings)
    assert not any(k.startswith("grpc.max_connection_age") for k, _ in server_options(server_settings(checkpoint_dir)))
    srv = ServerThread(settings).start()
    try:
        channel = grpc.insecure_channel(srv.grpc_target)
        states: list[str] = []
        channel.subscribe(lambda s: states.append(s.name))
        call = channel.unary_unary("/pvit6d.v1.PoseEstimation/ListObjects")
        assert call(b"", timeout=10) is not None
        time.sleep(3.0)  # past age + grace
        assert call(b"", timeout=10) is not None
        channel.close()
    finally:
        srv.stop()
    first_ready = states.index("READY")
    # dropped after its age (the second call above then succeeded on a new connection; the channel's
    # state callbacks arrive asynchronously, so a second READY may not have been delivered yet)
    assert set(states[first_ready + 1:]) & {"IDLE", "CONNECTING", "TRANSIENT_FAILURE"}, states
