"""Readiness, overload, deadlines, cancellation, the watchdog and the graceful stop, end to end.

Where timing or control matters the engine runs a stub estimator (fixed service time, a gate the
test opens); readiness is checked with the real model behind a gated warm-up.
"""

from __future__ import annotations

import base64
import contextlib
import json
import queue
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grpc
import httpx
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from pvit6d.inference import PoseEstimator
from tests.service import images
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator

IMAGE = images.png(images.scene(3))
ONE = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}]


class GatedWarmup:
    """The real estimator whose warm-up waits for the test."""

    def __init__(self, est: PoseEstimator, gate: threading.Event) -> None:
        self._est, self._gate = est, gate

    def warmup(self, batch_sizes: Any = (1,)) -> None:
        self._gate.wait(60)
        self._est.warmup(batch_sizes)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._est, name)


def wait_for(cond: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not reached")
        time.sleep(0.005)


@contextlib.contextmanager
def gated(stub: StubEstimator) -> Iterator[None]:
    """Hold the stub's forward passes until the block ends (or the test opens the gate itself).
    Enter it inside a thread pool's `with`, so a failing test opens the gate before the pool joins."""
    stub.gate.clear()
    try:
        yield
    finally:
        stub.gate.set()


def counter(srv: ServerThread, name: str, **labels: str) -> float:
    return srv.app.metrics.registry.get_sample_value(name, labels or None) or 0.0


@pytest.fixture
def stub_server(checkpoint_dir, request):
    """A server on a gated stub; parametrise settings with @pytest.mark.parametrize('stub_server', [...])."""
    overrides = getattr(request, "param", {})
    stub = StubEstimator()
    stub.gate = threading.Event()
    stub.gate.set()
    settings = server_settings(checkpoint_dir, **{"max_batch_rois": 2, "max_wait_ms": 0.0, "max_queue_rois": 4,
                                                   "max_detections": 4, **overrides})
    srv = ServerThread(settings, load=lambda: stub).start()
    srv.stub = stub  # type: ignore[attr-defined]
    yield srv
    stub.gate.set()
    srv.stop()


def test_readiness_is_false_until_the_warm_up_is_done(checkpoint_dir):
    gate = threading.Event()
    est = PoseEstimator.from_checkpoint(checkpoint_dir, device="cpu", precision="fp32")
    srv = ServerThread(server_settings(checkpoint_dir), load=lambda: GatedWarmup(est, gate)).start(wait_ready=False)
    try:
        wait_for(lambda: srv.app.engine.estimator is None and srv.app.engine.state.value == "loading")
        time.sleep(0.2)
        for path in ("/healthz/ready", "/v2/health/ready"):
            r = httpx.get(srv.http_url + path)
            assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
        assert httpx.get(srv.http_url + "/healthz/live").status_code == 200
        with HttpPoseClient(srv.http_url) as http, GrpcPoseClient(srv.grpc_target) as rpc:
            with pytest.raises(PoseServiceError) as info:
                http.estimate(IMAGE, images.CAMERA, ONE)
            assert (info.value.status, info.value.code) == (503, "not_ready")
            with pytest.raises(PoseServiceError) as info:
                rpc.estimate(IMAGE, images.CAMERA, ONE)
            assert (info.value.status, info.value.code) == ("UNAVAILABLE", "not_ready")
            assert not rpc.ready("") and not rpc.ready("pvit6d.v1.PoseEstimation") and rpc.ready("liveness")
            gate.set()
            srv.wait_ready(60)
            assert httpx.get(srv.http_url + "/healthz/ready").status_code == 200
            wait_for(lambda: rpc.ready(""))
            assert len(http.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
            assert len(rpc.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
    finally:
        gate.set()
        srv.stop()


def test_a_bad_checkpoint_keeps_the_service_not_ready_with_a_clear_log_line(checkpoint_dir, tmp_path, caplog):
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in checkpoint_dir.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    weights = bad / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    srv = ServerThread(server_settings(bad)).start(wait_ready=False)
    try:
        wait_for(lambda: srv.app.engine.loaded.is_set(), 60)
        assert srv.app.engine.state.value == "failed" and "checksum" in srv.app.engine.error
        r = httpx.get(srv.http_url + "/healthz/ready")
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
        assert httpx.get(srv.http_url + "/healthz/live").status_code == 200
    finally:
        srv.stop()
    assert any("stays not ready" in rec.getMessage() and "checksum" in rec.getMessage() for rec in caplog.records)


def test_overload_is_refused_at_once_on_both_transports_and_admitted_requests_succeed(stub_server):
    srv, stub = stub_server, stub_server.stub
    with ThreadPoolExecutor(8) as pool, gated(stub):
        def rest_one(dets: list[dict] = ONE) -> Any:
            with HttpPoseClient(srv.http_url) as http:
                return http.estimate(IMAGE, images.CAMERA, dets)

        running = [pool.submit(rest_one, ONE * 2)]
        wait_for(lambda: stub.batches == [2])  # B = 2 RoIs on the device
        queued = [pool.submit(rest_one) for _ in range(4)]
        wait_for(lambda: srv.app.batcher.queued == 4)  # Q = 4 queued
        refused = []
        with HttpPoseClient(srv.http_url) as http, GrpcPoseClient(srv.grpc_target) as rpc:
            for client in (http, rpc) * 5:
                t0 = time.monotonic()
                with pytest.raises(PoseServiceError) as info:
                    client.estimate(IMAGE, images.CAMERA, ONE)
                refused.append((info.value.status, info.value.code, info.value.retry_after_s, time.monotonic() - t0))
        stub.gate.set()
        answers = [f.result(30) for f in running + queued]
    assert [len(a["poses"]) for a in answers] == [2, 1, 1, 1, 1]
    assert [r[:2] for r in refused] == [(503, "overloaded"), ("RESOURCE_EXHAUSTED", "overloaded")] * 5
    assert all(r[2] == 1.0 for r in refused if r[0] == 503)  # Retry-After
    assert max(r[3] for r in refused) < 1.0  # refused without waiting (a full round trip on a busy 2-core box)
    assert counter(srv, "pvit6d_requests_rejected_total", reason="overloaded") == 10


def test_expired_requests_are_answered_504_and_their_rois_never_reach_the_engine(stub_server):
    srv, stub = stub_server, stub_server.stub
    late = [{"obj_id": 2, "bbox": [1.0, 2.0, 30.0, 30.0]}]
    with ThreadPoolExecutor(3) as pool, gated(stub), HttpPoseClient(srv.http_url) as http, \
            GrpcPoseClient(srv.grpc_target) as rpc:
        blocker = pool.submit(lambda: HttpPoseClient(srv.http_url).estimate(IMAGE, images.CAMERA, ONE))
        wait_for(lambda: len(stub.batches) == 1)
        t0 = time.monotonic()
        rest = pool.submit(http.estimate, IMAGE, images.CAMERA, late, timeout_ms=1000)
        wait_for(lambda: srv.app.batcher.queued == 1)  # queued behind the gated batch
        with pytest.raises(PoseServiceError) as info:
            rest.result(30)
        assert (info.value.status, info.value.code) == (504, "deadline_exceeded")
        assert 0.9 < time.monotonic() - t0 < 5.0
        assert counter(srv, "pvit6d_rois_expired_total") == 1
        grpc_call = pool.submit(rpc.estimate, IMAGE, images.CAMERA, late, timeout_s=1.0)
        wait_for(lambda: srv.app.batcher.queued == 1)
        with pytest.raises(PoseServiceError) as info:
            grpc_call.result(30)
        assert info.value.status == "DEADLINE_EXCEEDED"
        wait_for(lambda: counter(srv, "pvit6d_rois_expired_total") == 2)  # also when gRPC cancelled the call first
        wait_for(lambda: counter(srv, "pvit6d_request_duration_seconds_count", transport="grpc",
                                 outcome="deadline") == 1)
        stub.gate.set()
        assert len(blocker.result(30)["poses"]) == 1
        assert len(http.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
    assert all(r.obj_id == 1 for r in stub.seen)  # the obj 2 RoIs expired in the queue
    assert srv.app.batcher.load == 0


def test_a_client_that_goes_away_has_its_queued_rois_dropped(stub_server):
    srv, stub = stub_server, stub_server.stub
    with ThreadPoolExecutor(2) as pool, gated(stub):
        blocker = pool.submit(lambda: HttpPoseClient(srv.http_url).estimate(IMAGE, images.CAMERA, ONE))
        wait_for(lambda: len(stub.batches) == 1)
        body = json.dumps({"camera": images.CAMERA, "detections": [{"obj_id": 2, "bbox": [5.0, 5.0, 20.0, 20.0]}],
                           "image_base64": base64.b64encode(IMAGE).decode()}).encode()
        sock = socket.create_connection(("127.0.0.1", srv.app.http_port))
        sock.sendall(b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                     + f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
        wait_for(lambda: srv.app.batcher.queued == 1)
        sock.close()  # the HTTP client goes away
        wait_for(lambda: counter(srv, "pvit6d_rois_cancelled_total") == 1 and srv.app.batcher.load == 0)
        channel = grpc.insecure_channel(srv.grpc_target)
        with GrpcPoseClient(srv.grpc_target) as rpc:
            call = channel.unary_unary("/pvit6d.v1.PoseEstimation/EstimatePoses")
            fut = call.future(rpc.request(IMAGE, images.CAMERA, [{"obj_id": 2, "bbox": [6.0, 6.0, 20.0, 20.0]}])
                              .SerializeToString())
            wait_for(lambda: srv.app.batcher.queued == 1)
            fut.cancel()  # the gRPC client cancels
        wait_for(lambda: counter(srv, "pvit6d_rois_cancelled_total") == 2)
        assert srv.app.batcher.load == 0
        stub.gate.set()
        assert len(blocker.result(30)["poses"]) == 1
        channel.close()
    assert all(r.obj_id == 1 for r in stub.seen)
    wait_for(lambda: counter(srv, "pvit6d_request_duration_seconds_count", transport="rest", outcome="cancelled") == 1)


@pytest.mark.parametrize("stub_server", [{"watchdog_s": 0.3}], indirect=True)
def test_a_hung_batch_trips_the_watchdog_and_the_service_reports_not_live(stub_server):
    srv, stub = stub_server, stub_server.stub
    stub.hang_s = 2.0
    with HttpPoseClient(srv.http_url) as http, GrpcPoseClient(srv.grpc_target) as rpc:
        with pytest.raises(PoseServiceError) as info:
            http.estimate(IMAGE, images.CAMERA, ONE)
        assert (info.value.status, info.value.code) == (500, "inference_timeout")
        for path in ("/healthz/live", "/healthz/ready", "/v2/health/live"):
            r = httpx.get(srv.http_url + path)
            assert r.status_code == 503 and r.json()["error"]["code"] == "engine_hung"
        wait_for(lambda: not rpc.ready("liveness"))
        assert not rpc.ready("")
        with pytest.raises(PoseServiceError) as info:
            rpc.estimate(IMAGE, images.CAMERA, ONE)
        assert (info.value.status, info.value.code) == ("UNAVAILABLE", "engine_hung")
    assert counter(srv, "pvit6d_live") == 0
    time.sleep(2.0)  # let the stub return


def test_stop_drops_readiness_at_once_and_answers_every_accepted_request(stub_server):
    srv, stub = stub_server, stub_server.stub
    with ThreadPoolExecutor(6) as pool, gated(stub):
        def rest_one() -> Any:
            with HttpPoseClient(srv.http_url) as http:
                return http.estimate(IMAGE, images.CAMERA, ONE)

        def grpc_one() -> Any:
            with GrpcPoseClient(srv.grpc_target) as rpc:
                return rpc.estimate(IMAGE, images.CAMERA, ONE)

        frames: queue.Queue = queue.Queue()

        def stream_one() -> Any:  # a robot stream with one frame in flight; its request side stays open
            with GrpcPoseClient(srv.grpc_target) as rpc:
                frames.put(rpc.request(IMAGE, images.CAMERA, ONE, image_id="frame-0"))
                return list(rpc.stream(iter(frames.get, None)))

        accepted = [pool.submit(rest_one), pool.submit(grpc_one), pool.submit(rest_one), pool.submit(grpc_one)]
        stream = pool.submit(stream_one)
        wait_for(lambda: srv.app.service.inflight == 5)
        srv.loop.call_soon_threadsafe(srv.app.request_stop)
        wait_for(lambda: not srv.app.service.ready, timeout=1.0)
        wait_for(lambda: srv.app.http is not None and srv.app.http.should_exit, timeout=1.0)
        time.sleep(0.3)
        with pytest.raises(httpx.TransportError):  # no new connections
            httpx.get(srv.http_url + "/healthz/ready", timeout=2)
        stub.gate.set()
        answers = [f.result(30) for f in accepted]
        streamed = stream.result(30)  # the stream ends (OK) after answering the frame it had read
        frames.put(None)
    assert all(len(a["poses"]) == 1 for a in answers)
    assert [(a["sequence"], a["image_id"], len(a["poses"])) for a in streamed] == [(0, "frame-0", 1)]
    srv.stop()
    assert srv.app.stopped.is_set()


def test_on_cuda_the_crops_are_made_on_the_engine_thread(checkpoint_dir):
    """With a CUDA estimator, prepare runs on the device worker; on the CPU it runs in the pool."""
    threads: dict[str, list[str]] = {"cuda": [], "cpu": []}
    for kind in ("cuda", "cpu"):
        stub = StubEstimator()
        stub.device.type = kind
        real = stub.prepare

        def prepare(*args: Any, _real: Any = real, _kind: str = kind, **kwargs: Any) -> Any:
            threads[_kind].append(threading.current_thread().name)
            return _real(*args, **kwargs)

        stub.prepare = prepare  # type: ignore[method-assign]
        srv = ServerThread(server_settings(checkpoint_dir), load=lambda s=stub: s).start()
        try:
            with HttpPoseClient(srv.http_url) as http:
                assert len(http.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
        finally:
            srv.stop()
    assert threads["cuda"] == ["pvit6d-engine"]
    assert len(threads["cpu"]) == 1 and threads["cpu"][0].startswith("pvit6d-pre")
