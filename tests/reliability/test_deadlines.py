"""Deadlines and cancellation at full size: with the device worker gated, 40 requests whose deadlines
pass in the queue (REST X-Request-Timeout-Ms and gRPC deadlines) and 40 whose clients go away (HTTP
disconnects, gRPC cancels); then the gate opens. None of their RoIs reaches the engine: the stub's
record and the engine's counter hold only the RoIs of the requests that were answered."""

from __future__ import annotations

import base64
import json
import socket
import threading
from concurrent.futures import ThreadPoolExecutor

import grpc
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from tests.service import images
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator
from tests.service.test_lifecycle import counter, gated, wait_for

pytestmark = pytest.mark.reliability

IMAGE = images.png(images.scene(4))
N_EACH = 20  # per transport, per kind (expiring, cancelled)


def boxes(tag: int, n: int) -> list[dict]:
    """n detections whose boxes encode `tag` (width 20 + tag / 100 px): every RoI is recognisable in the
    stub's record."""
    return [{"obj_id": 1 + k % 2, "bbox": [10.0 * k, 10.0, 20.0 + tag / 100, 20.0]} for k in range(n)]


def tag_of(bbox: tuple[float, ...]) -> int:
    return round((bbox[2] - 20.0) * 100)


def test_expired_and_cancelled_rois_never_reach_the_engine(checkpoint_dir, figures):
    stub = StubEstimator()
    stub.gate = threading.Event()
    stub.gate.set()
    settings = server_settings(checkpoint_dir, max_batch_rois=4, max_wait_ms=0.0, max_queue_rois=512,
                               max_detections=8)
    srv = ServerThread(settings, load=lambda: stub).start()
    doomed: set[int] = set()  # tags of requests whose RoIs must never reach the engine
    answered: set[int] = set()
    rng = [3, 1, 2]
    try:
        with ThreadPoolExecutor(2 * N_EACH + 4) as pool, gated(stub):
            blocker = pool.submit(lambda: HttpPoseClient(srv.http_url).estimate(IMAGE, images.CAMERA, boxes(1, 1)))
            answered.add(1)
            wait_for(lambda: len(stub.batches) == 1)
            n_doomed_rois = 0

            # deadlines that pass while the RoIs wait behind the gated batch
            def rest_expiring(tag: int, n: int, ms: float) -> str:
                with HttpPoseClient(srv.http_url) as http:
                    try:
                        http.estimate(IMAGE, images.CAMERA, boxes(tag, n), timeout_ms=ms)
                        return "ok"
                    except PoseServiceError as exc:
                        return f"{exc.status} {exc.code}"

            def grpc_expiring(tag: int, n: int, s: float) -> str:
                with GrpcPoseClient(srv.grpc_target) as rpc:
                    try:
                        rpc.estimate(IMAGE, images.CAMERA, boxes(tag, n), timeout_s=s)
                        return "ok"
                    except PoseServiceError as exc:
                        return exc.status

            expiring = []
            for i in range(N_EACH):
                n = rng[i % 3]
                tag = 100 + i
                doomed.add(tag)
                n_doomed_rois += n
                expiring.append(pool.submit(rest_expiring, tag, n, 500.0 + 20 * i))
                tag = 200 + i
                doomed.add(tag)
                n_doomed_rois += n
                expiring.append(pool.submit(grpc_expiring, tag, n, 0.5 + 0.02 * i))
            expired_answers = [f.result(30) for f in expiring]
            n_expired_rois = n_doomed_rois

            # clients that go away while their RoIs are queued
            socks, futures = [], []
            channel = grpc.insecure_channel(srv.grpc_target)
            call = channel.unary_unary("/pvit6d.v1.PoseEstimation/EstimatePoses")
            with GrpcPoseClient(srv.grpc_target) as builder:
                for i in range(N_EACH):
                    n = rng[i % 3]
                    tag = 300 + i
                    doomed.add(tag)
                    body = json.dumps({"camera": images.CAMERA, "detections": boxes(tag, n),
                                       "image_base64": base64.b64encode(IMAGE).decode()}).encode()
                    sock = socket.create_connection(("127.0.0.1", srv.app.http_port))
                    sock.sendall(b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                                 + f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
                    socks.append(sock)
                    tag = 400 + i
                    doomed.add(tag)
                    futures.append(call.future(builder.request(IMAGE, images.CAMERA, boxes(tag, n))
                                               .SerializeToString()))
                    n_doomed_rois += 2 * n
            queued_cancellable = n_doomed_rois - n_expired_rois
            wait_for(lambda: srv.app.batcher.queued == queued_cancellable, timeout=30)
            for sock in socks:
                sock.close()
            for fut in futures:
                fut.cancel()
            wait_for(lambda: srv.app.batcher.load == 0, timeout=30)
            channel.close()
            stub.gate.set()
            assert len(blocker.result(30)["poses"]) == 1
            later = []
            with HttpPoseClient(srv.http_url) as http, GrpcPoseClient(srv.grpc_target) as rpc:
                for i in range(10):
                    client = http if i % 2 else rpc
                    later.append(client.estimate(IMAGE, images.CAMERA, boxes(500 + i, 1 + i % 3)))
                    answered.add(500 + i)
        reached = {tag_of(r.bbox) for r in stub.seen}
        engine_rois = counter(srv, "pvit6d_engine_rois_total")
        expired = counter(srv, "pvit6d_rois_expired_total")
        cancelled = counter(srv, "pvit6d_rois_cancelled_total")
    finally:
        stub.gate.set()
        srv.stop()
    n_answered_rois = 1 + sum(1 + i % 3 for i in range(10))
    leaked = reached & doomed
    # a doomed RoI leaves the queue expired or cancelled (a gRPC deadline may arrive as a cancellation),
    # or never entered it (its deadline passed while its image was decoded)
    ok = (not leaked and reached == answered and engine_rois == n_answered_rois == len(stub.seen)
          and expired + cancelled <= n_doomed_rois and cancelled >= queued_cancellable)
    n_504 = sum(a.endswith("deadline_exceeded") or a == "DEADLINE_EXCEEDED" for a in expired_answers)
    figures.record("deadlines", passed=ok,
                   measured=f"{2 * N_EACH} expiring requests ({n_expired_rois} RoIs: {n_504} answered 504 / "
                            f"DEADLINE_EXCEEDED) and {2 * N_EACH} cancelled ({n_doomed_rois - n_expired_rois} RoIs); "
                            f"RoIs of theirs reaching the engine: {len(leaked)}; "
                            f"engine counter {engine_rois:.0f} = the {n_answered_rois} RoIs answered; expired counter "
                            f"{expired:.0f}, cancelled counter {cancelled:.0f} (of {n_doomed_rois}; the others "
                            f"expired before they were queued)",
                   leaked=len(leaked), expired=expired, cancelled=cancelled)
    assert expired_answers == ["504 deadline_exceeded", "DEADLINE_EXCEEDED"] * N_EACH
    assert leaked == set()
    assert reached == answered
    assert engine_rois == n_answered_rois == len(stub.seen)
    assert expired + cancelled <= n_doomed_rois
    assert expired >= n_expired_rois // 2 and cancelled >= queued_cancellable
    assert all(len(a["poses"]) >= 1 for a in later)
