"""Calibrated per-object thresholds served end to end (issue 23, point 3), over REST and gRPC.

A stub estimator whose confidences are set per object (object 1: 0.6, object 2: 0.45) carries the
hand-made calibration of tests/service/calibrations.py (0.9: object 1 at 0.6, object 2 without a
threshold; 0.75: 0.3 and 0.5; 0.5: object 1 only), so every answer is known exactly. A real small
checkpoint with a saved calibration checks the load path, and a tampered calibration.json must keep
the service not ready.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from pvit6d.inference import Detection, PoseEstimator
from service.rest_schemas import PosesResponse
from tests.service import images
from tests.service.calibrations import STUB_TABLE, calibrated_copy, calibration_set
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator
from tests.service.test_commands import predict

IMAGE = images.png(images.scene(2))
DETS = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}, {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0]},
        {"obj_id": 99, "bbox": [10.0, 10.0, 20.0, 20.0]}, {"obj_id": 2, "bbox": [250.0, 150.0, 40.0, 80.0]}]
CONFIDENCES = {1: 0.6, 2: 0.45}
UNKNOWN = (2, 99, "unknown_object", None, None, None)


def calibrated_stub(calibrated: bool = True) -> StubEstimator:
    stub = StubEstimator()
    stub.confidences = dict(CONFIDENCES)
    stub.calibration = calibration_set(STUB_TABLE) if calibrated else None
    return stub


def start(checkpoint_dir: Path, stub: StubEstimator, wait_ready: bool = True, **overrides: object) -> ServerThread:
    return ServerThread(server_settings(checkpoint_dir, **overrides), load=lambda: stub).start(wait_ready=wait_ready)


@pytest.fixture(scope="module")
def stub_server(checkpoint_dir):
    srv = start(checkpoint_dir, calibrated_stub())
    yield srv
    srv.stop()


def summary(answer: dict) -> dict:
    """What the thresholds decided: accepted (detection, obj_id, threshold, precision), rejected
    (detection, obj_id, reason, confidence, threshold, precision), and the request-level fields."""
    return {"poses": [(p["detection"], p["obj_id"], p["threshold"], p["calibrated_precision"])
                      for p in answer["poses"]],
            "rejected": [(r["detection"], r["obj_id"], r["reason"], r["confidence"], r["threshold"],
                          r["calibrated_precision"]) for r in answer["rejected"]],
            "min_confidence": answer["min_confidence"], "min_precision": answer["min_precision"]}


def answers(srv: ServerThread, **kw: object) -> dict[str, dict]:
    """The same request over REST multipart, REST JSON and gRPC."""
    with HttpPoseClient(srv.http_url) as http, GrpcPoseClient(srv.grpc_target) as rpc:
        out = {"multipart": http.estimate(IMAGE, images.CAMERA, DETS, **kw),
               "json": http.estimate(IMAGE, images.CAMERA, DETS, encoding="json", **kw),
               "grpc": rpc.estimate(IMAGE, images.CAMERA, DETS, **kw)}
    for answer in out.values():
        PosesResponse.model_validate(answer)
    return out


EXPECTED = {
    "default (the highest precision, 0.9)": ({}, {
        "poses": [(0, 1, 0.6, 0.9)],  # confidence 0.6 == threshold 0.6: accepted
        "rejected": [(1, 2, "not_calibrated", 0.45, None, 0.9), UNKNOWN, (3, 2, "not_calibrated", 0.45, None, 0.9)],
        "min_confidence": None, "min_precision": 0.9}),
    "min_precision 0.75": ({"min_precision": 0.75}, {
        "poses": [(0, 1, 0.3, 0.75)],
        "rejected": [(1, 2, "below_threshold", 0.45, 0.5, 0.75), UNKNOWN, (3, 2, "below_threshold", 0.45, 0.5, 0.75)],
        "min_confidence": None, "min_precision": 0.75}),
    "min_precision 0.5 (object 2 not in that calibration)": ({"min_precision": 0.5}, {
        "poses": [(0, 1, 0.1, 0.5)],
        "rejected": [(1, 2, "not_calibrated", 0.45, None, 0.5), UNKNOWN, (3, 2, "not_calibrated", 0.45, None, 0.5)],
        "min_confidence": None, "min_precision": 0.5}),
    "min_confidence 0.5 (a global number)": ({"min_confidence": 0.5}, {
        "poses": [(0, 1, 0.5, None)],
        "rejected": [(1, 2, "below_threshold", 0.45, 0.5, None), UNKNOWN, (3, 2, "below_threshold", 0.45, 0.5, None)],
        "min_confidence": 0.5, "min_precision": None}),
    "min_confidence 0.4": ({"min_confidence": 0.4}, {
        "poses": [(0, 1, 0.4, None), (1, 2, 0.4, None), (3, 2, 0.4, None)], "rejected": [UNKNOWN],
        "min_confidence": 0.4, "min_precision": None}),
}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_calibrated_thresholds_apply_per_object_on_every_transport(stub_server, name):
    kw, expected = EXPECTED[name]
    for transport, answer in answers(stub_server, **kw).items():
        assert summary(answer) == expected, transport


def test_the_outcomes_are_counted_per_object_and_precision_beside_the_expected_rejection_share(checkpoint_dir):
    srv = start(checkpoint_dir, calibrated_stub())
    try:
        with HttpPoseClient(srv.http_url) as http:
            for _ in range(3):
                http.estimate(IMAGE, images.CAMERA, DETS)  # default: 0.9
            http.estimate(IMAGE, images.CAMERA, DETS, min_precision=0.75)
            http.estimate(IMAGE, images.CAMERA, DETS, min_confidence=0.1)
        text = httpx.get(srv.http_url + "/metrics").text
        value = srv.app.metrics.registry.get_sample_value

        def calibrated(obj: int, precision: str, outcome: str) -> float | None:
            return value("pvit6d_calibrated_poses_total", {"obj_id": str(obj), "precision": precision,
                                                           "outcome": outcome})

        assert (calibrated(1, "0.9", "accepted"), calibrated(2, "0.9", "not_calibrated")) == (3.0, 6.0)
        assert (calibrated(1, "0.75", "accepted"), calibrated(2, "0.75", "below_threshold")) == (1.0, 2.0)
        assert calibrated(2, "0.5", "accepted") == 0.0  # created at load, before any traffic
        # the global threshold's poses count in pvit6d_poses_total only
        assert value("pvit6d_poses_total", {"obj_id": "2", "outcome": "accepted"}) == 2.0
        assert value("pvit6d_poses_total", {"obj_id": "2", "outcome": "not_calibrated"}) == 6.0
        assert value("pvit6d_poses_total", {"obj_id": "2", "outcome": "below_threshold"}) == 2.0
        ratio = {(o, p): value("pvit6d_calibration_rejected_ratio", {"obj_id": str(o), "precision": p})
                 for o, p in ((1, "0.9"), (2, "0.9"), (1, "0.75"), (2, "0.75"), (1, "0.5"), (2, "0.5"))}
        assert ratio == {(1, "0.9"): 0.25, (2, "0.9"): 1.0, (1, "0.75"): pytest.approx(0.1), (2, "0.75"): 0.25,
                         (1, "0.5"): 0.0, (2, "0.5"): None}
        assert value("pvit6d_calibration_threshold", {"obj_id": "1", "precision": "0.9"}) == 0.6
        assert value("pvit6d_calibration_threshold", {"obj_id": "2", "precision": "0.9"}) is None
        assert 'pvit6d_calibration_rejected_ratio{obj_id="1",precision="0.9"} 0.25' in text
    finally:
        srv.stop()


@pytest.mark.parametrize(("kw", "status", "code"), [
    ({"min_precision": 0.8}, 400, "unknown_precision"),
    ({"min_precision": 0.0}, 400, "invalid_min_precision"),
    ({"min_precision": 1.0}, 400, "invalid_min_precision"),
    ({"min_precision": 1.5}, 400, "invalid_min_precision"),
    ({"min_precision": -0.25}, 400, "invalid_min_precision"),
    ({"min_precision": math.nan}, 400, "invalid_min_precision"),
    ({"min_precision": 0.9, "min_confidence": 0.5}, 400, "conflicting_thresholds"),
])
def test_bad_min_precision_values_get_their_codes_on_both_transports(stub_server, kw, status, code):
    with HttpPoseClient(stub_server.http_url) as http, GrpcPoseClient(stub_server.grpc_target) as rpc:
        with pytest.raises(PoseServiceError) as rest:
            http.estimate(IMAGE, images.CAMERA, DETS, **kw)  # multipart: the request part allows NaN
        with pytest.raises(PoseServiceError) as grpc_error:
            rpc.estimate(IMAGE, images.CAMERA, DETS, **kw)
    assert (rest.value.status, rest.value.code) == (status, code)
    assert (grpc_error.value.status, grpc_error.value.code) == ("INVALID_ARGUMENT", code)
    assert rest.value.message == grpc_error.value.message


def test_a_min_precision_of_the_wrong_json_type_is_an_invalid_request(stub_server):
    for value in ("0.9", True, [0.9]):
        body = {"camera": images.CAMERA, "detections": DETS[:1], "min_precision": value}
        r = httpx.post(stub_server.http_url + "/v1/poses", files={"image": ("i", IMAGE), "request": (
            None, json.dumps(body), "application/json")})
        assert r.status_code == 400 and r.json()["error"]["code"] == "invalid_request", r.text
        assert "min_precision" in r.json()["error"]["message"]


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_pvit6d_predict_sends_min_precision_and_prints_the_thresholds(stub_server, tmp_path, capsys, transport):
    image, dets = tmp_path / "scene.png", tmp_path / "dets.json"
    image.write_bytes(IMAGE)
    dets.write_text(json.dumps(DETS))
    where = ["--url", stub_server.http_url] if transport == "http" else ["--grpc", stub_server.grpc_target]
    argv = [str(image), "--camera", "300,300,160,120", "--detections", str(dets), *where]
    assert predict([*argv, "--min-precision", "0.75"]) == 0
    assert summary(json.loads(capsys.readouterr().out)) == EXPECTED["min_precision 0.75"][1]
    assert predict([*argv, "--min-precision", "0.8"]) == 1
    assert "unknown_precision" in capsys.readouterr().err


def test_the_model_route_says_which_thresholds_apply_by_default(stub_server, checkpoint_dir):
    serving = httpx.get(stub_server.http_url + "/v1/model").json()["serving"]
    assert (serving["min_confidence"], serving["min_precision"]) == (None, 0.9)
    srv = start(checkpoint_dir, calibrated_stub(), min_confidence=0.2)
    try:
        serving = httpx.get(srv.http_url + "/v1/model").json()["serving"]
        assert (serving["min_confidence"], serving["min_precision"]) == (0.2, None)
        # a global default, and still a request may ask for a stored precision
        assert summary(answers(srv)["grpc"])["poses"] == [(0, 1, 0.2, None), (1, 2, 0.2, None), (3, 2, 0.2, None)]
        assert summary(answers(srv, min_precision=0.75)["grpc"]) == EXPECTED["min_precision 0.75"][1]
    finally:
        srv.stop()


def test_pvit6d_min_precision_picks_the_default_calibration(checkpoint_dir):
    srv = start(checkpoint_dir, calibrated_stub(), min_precision=0.75)
    try:
        for transport, answer in answers(srv).items():
            assert summary(answer) == EXPECTED["min_precision 0.75"][1], transport
    finally:
        srv.stop()


def wait_loaded(srv: ServerThread, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not srv.app.engine.loaded.is_set():
        assert time.monotonic() < deadline, "the model load did not end"
        time.sleep(0.01)


def error_lines(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [rec.getMessage() for rec in caplog.records if rec.levelno >= logging.ERROR]


@pytest.mark.parametrize(("calibrated", "overrides", "words"), [
    (True, {"min_precision": 0.95}, "PVIT6D_MIN_PRECISION=0.95, but the model carries calibrations for precisions "
                                    "0.9, 0.75, 0.5 only"),
    (False, {"min_confidence": "calibrated"}, "PVIT6D_MIN_CONFIDENCE=calibrated asks for calibrated thresholds, "
                                              "but the model carries no calibration"),
])
def test_threshold_settings_the_model_cannot_honour_keep_it_not_ready_with_one_line(checkpoint_dir, caplog,
                                                                                   calibrated, overrides, words):
    srv = start(checkpoint_dir, calibrated_stub(calibrated), wait_ready=False, **overrides)
    try:
        wait_loaded(srv)
        r = httpx.get(srv.http_url + "/healthz/ready")
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
        with GrpcPoseClient(srv.grpc_target) as rpc, pytest.raises(PoseServiceError) as info:
            rpc.estimate(IMAGE, images.CAMERA, DETS)
        assert (info.value.status, info.value.code) == ("UNAVAILABLE", "not_ready")
    finally:
        srv.stop()
    [line] = error_lines(caplog)
    assert "stays not ready" in line and "ThresholdSettingsError" in line and words in line


def test_a_model_without_calibration_keeps_the_global_threshold_of_zero(checkpoint_dir):
    srv = start(checkpoint_dir, calibrated_stub(calibrated=False))
    try:
        everything = {"poses": [(0, 1, 0.0, None), (1, 2, 0.0, None), (3, 2, 0.0, None)], "rejected": [UNKNOWN],
                      "min_confidence": 0.0, "min_precision": None}
        for transport, answer in answers(srv).items():
            assert summary(answer) == everything, transport
        assert summary(answers(srv, min_confidence=0.5)["json"]) == EXPECTED["min_confidence 0.5 (a global number)"][1]
        with HttpPoseClient(srv.http_url) as http, pytest.raises(PoseServiceError) as info:
            http.estimate(IMAGE, images.CAMERA, DETS, min_precision=0.9)
        assert info.value.code == "unknown_precision" and "carries no calibration" in info.value.message
        text = httpx.get(srv.http_url + "/metrics").text
        assert "pvit6d_calibrated_poses_total{" not in text and "pvit6d_calibration_rejected_ratio{" not in text
        serving = httpx.get(srv.http_url + "/v1/model").json()["serving"]
        assert (serving["min_confidence"], serving["min_precision"]) == (0.0, None)
    finally:
        srv.stop()


# -- a real checkpoint with a saved calibration ------------------------------------------------------

REAL_DETS = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}, {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0]},
             {"obj_id": 1, "bbox": [200.0, 60.0, 70.0, 50.0]}]


@pytest.fixture(scope="module")
def real_calibrated(checkpoint_dir, tmp_path_factory) -> tuple[Path, dict[int, float]]:
    """The test checkpoint with a calibration made from its own confidences on REAL_DETS: at 0.9 every
    refined object's threshold sits just under its lowest confidence (all accepted), at 0.75 just above
    its highest (all rejected); {detection: confidence} alongside."""
    est = PoseEstimator.from_checkpoint(checkpoint_dir, device="cpu", precision="fp32")
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(IMAGE, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    poses, _ = est.estimate(rgb, images.K, [Detection(d["obj_id"], tuple(d["bbox"])) for d in REAL_DETS])
    by_object: dict[int, list[float]] = {}
    for p in poses:
        by_object.setdefault(int(p.obj_id), []).append(float(p.confidence))
    table = {0.9: {o: (min(c) - 1e-3, 20, 25) for o, c in by_object.items()},
             0.75: {o: (max(c) + 1e-3, 0, 25) for o, c in by_object.items()}}
    ckpt = calibrated_copy(checkpoint_dir, tmp_path_factory.mktemp("calibrated") / "ckpt", table)
    return ckpt, {int(p.detection): float(p.confidence) for p in poses}


def test_a_real_checkpoint_serves_its_saved_calibration(real_calibrated):
    ckpt, confidences = real_calibrated
    srv = ServerThread(server_settings(ckpt)).start()
    try:
        with HttpPoseClient(srv.http_url) as http, GrpcPoseClient(srv.grpc_target) as rpc:
            assert http.model()["calibration"] == {"precisions": [0.9, 0.75], "default_precision": 0.9}
            for answer in (http.estimate(IMAGE, images.CAMERA, REAL_DETS),
                           rpc.estimate(IMAGE, images.CAMERA, REAL_DETS)):
                assert answer["min_precision"] == 0.9 and not answer["rejected"]
                assert [p["detection"] for p in answer["poses"]] == [0, 1, 2]
                for p in answer["poses"]:
                    assert p["calibrated_precision"] == 0.9 and p["threshold"] < p["confidence"]
                    assert p["confidence"] == pytest.approx(confidences[p["detection"]], abs=1e-4)
            for answer in (http.estimate(IMAGE, images.CAMERA, REAL_DETS, min_precision=0.75),
                           rpc.estimate(IMAGE, images.CAMERA, REAL_DETS, min_precision=0.75)):
                assert not answer["poses"] and [r["reason"] for r in answer["rejected"]] == ["below_threshold"] * 3
                for r in answer["rejected"]:
                    assert r["calibrated_precision"] == 0.75 and r["threshold"] > r["confidence"]
    finally:
        srv.stop()


def test_a_tampered_calibration_keeps_the_service_not_ready_with_one_clear_line(real_calibrated, tmp_path, caplog):
    ckpt, _ = real_calibrated
    bad = tmp_path / "tampered"
    for f in ckpt.iterdir():
        (bad / f.name).parent.mkdir(exist_ok=True)
        (bad / f.name).write_bytes(f.read_bytes())
    path = bad / "calibration.json"
    data = json.loads(path.read_text())
    entry = next(iter(data["calibrations"][0]["objects"].values()))
    entry["threshold"] = 0.0  # accept everything: exactly what the checksum must stop
    path.write_text(json.dumps(data, indent=1) + "\n")
    srv = ServerThread(server_settings(bad)).start(wait_ready=False)
    try:
        wait_loaded(srv)
        assert srv.app.engine.state.value == "failed"
        assert httpx.get(srv.http_url + "/healthz/ready").json()["error"]["code"] == "not_ready"
        assert httpx.get(srv.http_url + "/healthz/live").status_code == 200
    finally:
        srv.stop()
    [line] = error_lines(caplog)
    assert "stays not ready" in line and "CheckpointError" in line and "checksum mismatch" in line
    assert str(path) in line
