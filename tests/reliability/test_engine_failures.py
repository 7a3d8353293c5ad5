"""Engine failures under load: a worker exception in every 10th batch fails exactly the requests with
a RoI in those batches (500 / INTERNAL inference_failed) and the others succeed with their own poses;
a batch that hangs trips the watchdog (its requests fail, the queued ones get engine_hung, the
service reports not live on REST, gRPC health and /metrics)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from tests.service import images
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator
from tests.service.test_lifecycle import counter, wait_for

pytestmark = pytest.mark.reliability

IMAGE = images.png(images.scene(5))
N_REQUESTS = 200


class RecordingStub(StubEstimator):
    """Records the boxes of every batch (in order) and when each batch started; can hang one batch."""

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.members: list[list[tuple[float, ...]]] = []
        self.started: list[float] = []
        self.hang_batch = 0  # 1-based index of the batch that hangs (0: none)
        self.hang_for_s = 0.0

    def predict(self, rois):
        with self._lock:
            self.members.append([tuple(r.bbox) for r in rois])
            self.started.append(time.monotonic())
            n = len(self.members)
        if n == self.hang_batch:
            time.sleep(self.hang_for_s)
        return super().predict(rois)


def dets(i: int) -> list[dict]:
    """1-3 detections unique to request i (the width encodes i, the x position the detection)."""
    return [{"obj_id": 1 + k % 2, "bbox": [10.0 * k, 5.0, 20.0 + i / 1000, 20.0]} for k in range(1 + i % 3)]


def send(srv: ServerThread, i: int) -> tuple[str, Any]:
    try:
        if i % 2:
            with GrpcPoseClient(srv.grpc_target, timeout_s=60) as rpc:
                return "ok", rpc.estimate(IMAGE, images.CAMERA, dets(i))
        with HttpPoseClient(srv.http_url, timeout_s=60) as http:
            return "ok", http.estimate(IMAGE, images.CAMERA, dets(i))
    except PoseServiceError as exc:
        return f"{exc.status} {exc.code}", None


def test_an_exception_in_every_10th_batch_fails_exactly_those_requests(checkpoint_dir, figures):
    stub = RecordingStub(service_time_s=0.004)
    stub.fail_every = 10
    settings = server_settings(checkpoint_dir, max_batch_rois=4, max_wait_ms=2.0, max_queue_rois=256,
                               max_detections=4)
    srv = ServerThread(settings, load=lambda: stub).start()
    try:
        with ThreadPoolExecutor(16) as pool:
            answers = list(pool.map(lambda i: send(srv, i), range(N_REQUESTS)))
        failures = counter(srv, "pvit6d_batch_failures_total", reason="exception")
        live, ready = srv.app.engine.live, srv.app.service.ready
    finally:
        srv.stop()
    failed_batches = {k for k in range(len(stub.members)) if (k + 1) % 10 == 0}
    in_failed = {box for k in failed_batches for box in stub.members[k]}
    wrong = []
    for i, (status, answer) in enumerate(answers):
        boxes = {tuple(d["bbox"]) for d in dets(i)}
        should_fail = bool(boxes & in_failed)
        if should_fail:
            if status not in ("500 inference_failed", "INTERNAL inference_failed"):
                wrong.append((i, "should fail", status))
        elif status != "ok" or [p["t"] for p in answer["poses"]] != [[d["bbox"][0], d["bbox"][1], 1000.0 + d["bbox"][2]]
                                                                     for d in dets(i)]:
            wrong.append((i, "should succeed", status))
    n_failed = sum(s != "ok" for s, _ in answers)
    ok = not wrong and failures == len(failed_batches) and live and ready
    figures.record("batch_failures", passed=ok,
                   measured=f"{N_REQUESTS} requests (REST + gRPC) in {len(stub.members)} batches, "
                            f"{len(failed_batches)} of them raising: {n_failed} requests failed (500 / INTERNAL), all "
                            f"with a RoI in a failing batch; {N_REQUESTS - n_failed} succeeded with their own poses; "
                            f"{len(wrong)} misclassified; worker live afterwards",
                   failed_batches=len(failed_batches), failed_requests=n_failed, wrong=len(wrong))
    assert wrong == []
    assert failures == len(failed_batches) >= 3
    assert live and ready


def test_a_hung_batch_under_load_trips_the_watchdog(checkpoint_dir, figures):
    stub = RecordingStub(service_time_s=0.01)
    stub.hang_batch, stub.hang_for_s = 6, 4.0
    watchdog_s = 0.5
    settings = server_settings(checkpoint_dir, max_batch_rois=4, max_wait_ms=2.0, max_queue_rois=256,
                               max_detections=4, watchdog_s=watchdog_s)
    srv = ServerThread(settings, load=lambda: stub).start()
    try:
        done_at: dict[int, float] = {}

        def timed(i: int) -> tuple[str, Any]:
            out = send(srv, i)
            done_at[i] = time.monotonic()
            return out

        with ThreadPoolExecutor(12) as pool:
            answers = list(pool.map(timed, range(40)))
        hung_started = stub.started[stub.hang_batch - 1]
        hung_boxes = set(stub.members[stub.hang_batch - 1])
        live_http = httpx.get(srv.http_url + "/healthz/live", timeout=10)
        ready_http = httpx.get(srv.http_url + "/healthz/ready", timeout=10)
        with GrpcPoseClient(srv.grpc_target, timeout_s=10) as rpc:
            wait_for(lambda: not rpc.ready("liveness"), timeout=5)
            grpc_live, grpc_ready = rpc.ready("liveness"), rpc.ready("")
        live_metric = counter(srv, "pvit6d_live")
        watchdog_failures = counter(srv, "pvit6d_batch_failures_total", reason="watchdog")
        after = send(srv, 999)
    finally:
        time.sleep(max(0.0, hung_started + stub.hang_for_s + 0.2 - time.monotonic()))  # let the stub return
        srv.stop()
    timeouts = [i for i, (s, _) in enumerate(answers) if s.endswith("inference_timeout")]
    hung = [i for i, (s, _) in enumerate(answers) if s.endswith("engine_hung")]
    okays = [i for i, (s, _) in enumerate(answers) if s == "ok"]
    in_hung = [i for i in range(40) if {tuple(d["bbox"]) for d in dets(i)} & hung_boxes]
    tripped_after = min(done_at[i] for i in timeouts) - hung_started if timeouts else float("inf")
    ok = (sorted(timeouts) == sorted(in_hung) and len(okays) + len(timeouts) + len(hung) == 40
          and tripped_after < watchdog_s + 0.5 and live_http.status_code == 503 and ready_http.status_code == 503
          and not grpc_live and not grpc_ready and live_metric == 0 and watchdog_failures == 1
          and after[0].endswith("engine_hung"))
    figures.record("watchdog", passed=ok,
                   measured=f"batch {stub.hang_batch} hung for {stub.hang_for_s:.0f} s (watchdog {watchdog_s} s): its "
                            f"{len(timeouts)} request{'' if len(timeouts) == 1 else 's'} answered 500 "
                            f"inference_timeout {tripped_after:.2f} s after it "
                            f"started, {len(hung)} queued/later ones 503 / UNAVAILABLE engine_hung, {len(okays)} "
                            f"earlier ones ok; /healthz/live {live_http.status_code}, gRPC liveness "
                            f"{'SERVING' if grpc_live else 'NOT_SERVING'}, pvit6d_live {live_metric:.0f}",
                   tripped_after_s=tripped_after)
    assert sorted(timeouts) == sorted(in_hung) and timeouts
    assert len(okays) + len(timeouts) + len(hung) == 40 and hung
    assert tripped_after < watchdog_s + 0.5
    assert live_http.status_code == 503 and live_http.json()["error"]["code"] == "engine_hung"
    assert ready_http.status_code == 503
    assert not grpc_live and not grpc_ready and live_metric == 0 and watchdog_failures == 1
    assert after[0] in ("503 engine_hung", "UNAVAILABLE engine_hung")

