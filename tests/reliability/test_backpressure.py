"""Back-pressure at full size: with the device worker gated, B RoIs executing + Q queued + 10 more
requests gives exactly 10 immediate rejections (half REST, half gRPC); then all B + Q succeed, each
with its own pose."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from tests.service import images
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator
from tests.service.test_lifecycle import counter, gated, wait_for

pytestmark = pytest.mark.reliability

B, Q, EXTRA = 8, 32, 10
IMAGE = images.png(images.scene(3))


def box(i: int) -> list[float]:
    """A box unique to request i (the stub's pose is made from it: t = (x, y, 1000 + w))."""
    return [float(2 + i), float(3 + i % 50), float(20 + i % 7), 20.0]


def send(srv: ServerThread, i: int) -> dict[str, Any]:
    dets = [{"obj_id": 1 + i % 2, "bbox": box(i)}]
    if i % 2:
        with GrpcPoseClient(srv.grpc_target, timeout_s=60) as rpc:
            return rpc.estimate(IMAGE, images.CAMERA, dets)
    with HttpPoseClient(srv.http_url, timeout_s=60) as http:
        return http.estimate(IMAGE, images.CAMERA, dets)


def test_a_full_queue_rejects_exactly_the_extra_requests_at_once(checkpoint_dir, figures):
    stub = StubEstimator()
    stub.gate = threading.Event()
    stub.gate.set()
    # a long max_wait: the first B single-RoI requests form one full batch, the next ones queue
    settings = server_settings(checkpoint_dir, max_batch_rois=B, max_wait_ms=10_000.0, max_queue_rois=Q,
                               max_detections=4)
    srv = ServerThread(settings, load=lambda: stub).start()
    try:
        with ThreadPoolExecutor(B + Q) as pool, gated(stub):
            running = [pool.submit(send, srv, i) for i in range(B)]
            wait_for(lambda: stub.batches == [B], timeout=30)
            queued = [pool.submit(send, srv, B + i) for i in range(Q)]
            wait_for(lambda: srv.app.batcher.queued == Q, timeout=30)
            refused, seconds = [], []
            for i in range(EXTRA):
                t0 = time.monotonic()
                try:
                    send(srv, B + Q + i)
                    refused.append(("accepted", ""))
                except PoseServiceError as exc:
                    refused.append((exc.status, exc.code))
                seconds.append(time.monotonic() - t0)
            queue_at_rejection = srv.app.batcher.queued
            stub.gate.set()
            answers = [f.result(60) for f in running + queued]
        poses = [a["poses"] for a in answers]
        right = sum(len(p) == 1 and p[0]["t"] == [box(i)[0], box(i)[1], 1000.0 + box(i)[2]]
                    for i, p in enumerate(poses))
        rejected = counter(srv, "pvit6d_requests_rejected_total", reason="overloaded")
    finally:
        stub.gate.set()
        srv.stop()
    want = [(503, "overloaded"), ("RESOURCE_EXHAUSTED", "overloaded")] * (EXTRA // 2)
    n_refused = sum(r[1] == "overloaded" for r in refused)
    ok = refused == want and right == B + Q and rejected == EXTRA and len(stub.seen) == B + Q
    figures.record("back_pressure", passed=ok,
                   measured=f"B={B} executing + Q={Q} queued + {EXTRA} more: {n_refused} rejected"
                            f" (503 / RESOURCE_EXHAUSTED) in at most {max(seconds) * 1000:.0f} ms "
                            f"(median {sorted(seconds)[len(seconds) // 2] * 1000:.0f} ms); then {right} of {B + Q} "
                            f"succeeded with their own pose",
                   max_reject_ms=max(seconds) * 1000)
    assert refused == want
    assert queue_at_rejection == Q
    assert right == B + Q and len(stub.seen) == B + Q and stub.batches == [B] * ((B + Q) // B)
    assert rejected == EXTRA
    assert max(seconds) < 1.0  # answered while the worker was still gated: nothing waited for the queue
