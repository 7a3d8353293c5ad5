"""SIGTERM and SIGINT under load, against the server in its own process (the stub engine at a fixed
service time keeps ~100 requests in flight): readiness drops within 1 s of the signal (REST and gRPC
health), every request accepted before it (unary REST, unary gRPC, StreamPoses frames) is answered
with its own pose, and the process exits 0 within the drain timeout."""

from __future__ import annotations

import signal
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient
from tests.reliability.service_process import ServiceProcess
from tests.service import images

pytestmark = pytest.mark.reliability

N_UNARY = 80
N_STREAMS, FRAMES = 5, 4
DRAIN_TIMEOUT_S = 30
IMAGE = images.png(images.scene(6))


def dets(i: int) -> list[dict]:
    return [{"obj_id": 1 + k % 2, "bbox": [10.0 * k, 5.0, 20.0 + i / 1000, 20.0]} for k in range(1 + i % 2)]


def correct(answer: dict, i: int) -> bool:
    return [p["t"] for p in answer["poses"]] == [[d["bbox"][0], d["bbox"][1], 1000.0 + d["bbox"][2]] for d in dets(i)]


def readiness_lost_after(server: ServiceProcess, t_signal: float) -> tuple[float, float]:
    """Seconds from the signal until REST readiness and gRPC health stop answering 'ready'."""
    rest = grpc_ = None
    with GrpcPoseClient(server.grpc_target, timeout_s=0.5) as rpc:
        while (rest is None or grpc_ is None) and time.monotonic() - t_signal < 5:
            if rest is None:
                try:
                    if httpx.get(server.http_url + "/healthz/ready", timeout=0.5).status_code != 200:
                        rest = time.monotonic() - t_signal
                except httpx.TransportError:
                    rest = time.monotonic() - t_signal
            if grpc_ is None and not rpc.ready(""):
                grpc_ = time.monotonic() - t_signal
            time.sleep(0.01)
    return (rest if rest is not None else float("inf")), (grpc_ if grpc_ is not None else float("inf"))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_signal_under_load_answers_every_accepted_request(tmp_path, figures, sig):
    env = {"PVIT6D_MAX_BATCH_ROIS": 4, "PVIT6D_MAX_WAIT_MS": 2, "PVIT6D_MAX_QUEUE_ROIS": 512,
           "PVIT6D_DRAIN_TIMEOUT_S": DRAIN_TIMEOUT_S, "PVIT6D_WARMUP_BATCH_SIZES": "1", "PVIT6D_LOG_LEVEL": "info",
           "STUB_SERVICE_TIME_S": 0.1}
    server = ServiceProcess(tmp_path / "server.log", env, module="tests.reliability.stub_service").start()
    done: list[int] = []

    def unary(i: int) -> dict[str, Any]:
        try:
            if i % 2:
                with GrpcPoseClient(server.grpc_target, timeout_s=60) as rpc:
                    return rpc.estimate(IMAGE, images.CAMERA, dets(i))
            with HttpPoseClient(server.http_url, timeout_s=60) as http:
                return http.estimate(IMAGE, images.CAMERA, dets(i))
        finally:
            done.append(i)

    def stream(s: int) -> list[dict[str, Any]]:
        with GrpcPoseClient(server.grpc_target, timeout_s=60) as rpc:
            frames = [rpc.request(IMAGE, images.CAMERA, dets(1000 + s * FRAMES + f), image_id=str(f))
                      for f in range(FRAMES)]
            try:
                return list(rpc.stream(iter(frames)))
            finally:
                done.extend([-1] * FRAMES)

    try:
        with ThreadPoolExecutor(N_UNARY + N_STREAMS) as pool:
            unaries = [pool.submit(unary, i) for i in range(N_UNARY)]
            streams = [pool.submit(stream, s) for s in range(N_STREAMS)]
            expected = N_UNARY + N_STREAMS * FRAMES
            deadline = time.monotonic() + 60
            while server.gauge("pvit6d_inflight_requests") + len(done) < expected:  # all accepted
                assert time.monotonic() < deadline, "the requests were not all accepted"
                time.sleep(0.01)
            in_flight = server.gauge("pvit6d_inflight_requests")
            server.signal(sig)
            t_signal = time.monotonic()
            rest_lost, grpc_lost = readiness_lost_after(server, t_signal)
            answers = [f.result(90) for f in unaries]
            streamed = [f.result(90) for f in streams]
        rc = server.wait(DRAIN_TIMEOUT_S + 10)
        exit_s = time.monotonic() - t_signal
    finally:
        server.stop()
    log = server.log()
    right = sum(correct(a, i) for i, a in enumerate(answers))
    stream_right = sum(len(frames) == FRAMES and all(f.get("sequence") == k and correct(f, 1000 + s * FRAMES + k)
                                                     for k, f in enumerate(frames))
                       for s, frames in enumerate(streamed))
    name = "sigterm" if sig == signal.SIGTERM else "sigint"
    ok = (rc == 0 and max(rest_lost, grpc_lost) < 1.0 and right == N_UNARY and stream_right == N_STREAMS
          and exit_s < DRAIN_TIMEOUT_S and "Traceback" not in log)
    figures.record(name, passed=ok,
                   measured=f"{in_flight:.0f} requests in flight at the signal ({N_UNARY} unary REST/gRPC + "
                            f"{N_STREAMS} streams x {FRAMES} frames): readiness false after {rest_lost * 1000:.0f} ms "
                            f"(REST) / {grpc_lost * 1000:.0f} ms (gRPC health); {right}/{N_UNARY} unary and "
                            f"{stream_right}/{N_STREAMS} streams answered correctly; exit {rc} after {exit_s:.1f} s "
                            f"(drain timeout {DRAIN_TIMEOUT_S} s)",
                   readiness_ms=max(rest_lost, grpc_lost) * 1000, exit_s=exit_s, in_flight=in_flight)
    assert rc == 0, log[-3000:]
    assert rest_lost < 1.0 and grpc_lost < 1.0
    assert right == N_UNARY and stream_right == N_STREAMS
    assert exit_s < DRAIN_TIMEOUT_S
    assert "stopping: readiness is false" in log and "Traceback" not in log
    assert in_flight >= N_UNARY // 4  # the signal came with much still to do
