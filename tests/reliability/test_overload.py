"""Overload at 3x capacity for 60 s over REST and gRPC at once, against the server in its own process on
the stub engine (fixed service time, so the capacity is known: max_batch_rois / service time).

Every request must be answered, with success or the explicit overload code (503 / RESOURCE_EXHAUSTED
`overloaded`); no connection errors or client time-outs; rejections answered with p99 <= 20 ms;
goodput (RoIs answered successfully per second) >= 0.9x capacity; the queue back to 0 within 2 s of
the last arrival. PVIT6D_RELIABILITY_QUICK=1 runs 10 s instead of 60 s.
"""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest

from bench.load_generator import (
    OK,
    OVERLOADED,
    GrpcTarget,
    HttpTarget,
    Outcome,
    freeze_gc,
    make_payloads,
    open_loop,
    percentile,
)
from tests.reliability.conftest import sized
from tests.reliability.service_process import ServiceProcess

pytestmark = pytest.mark.reliability

DURATION_S = sized(60.0, 10.0)
BATCH = 8
SERVICE_TIME_S = 0.08  # per batch: capacity = 8 / 0.08 = 100 RoIs/s
CAPACITY = BATCH / SERVICE_TIME_S
OVERLOAD = 3.0
MAX_ROIS = 8  # 1..8 detections per request (mean 4.5), as in the service benchmark
WARMUP_S = 2.0
STALE_RETRIES: list[int] = []  # REST requests resent after a reused connection turned out closed


async def sample_queue(url: str, stop: asyncio.Event, out: list[tuple[float, float]]) -> None:
    async with httpx.AsyncClient(base_url=url, timeout=5) as client:
        while not stop.is_set():
            text = (await client.get("/metrics")).text
            value = next(float(line.split()[1]) for line in text.splitlines() if line.startswith("pvit6d_queue_rois "))
            out.append((time.monotonic(), value))
            await asyncio.sleep(0.05)


async def drive(server: ServiceProcess) -> tuple[list[Outcome], list[Outcome], list[tuple[float, float]], float, float]:
    payloads = make_payloads((1, 2), n=64, seed=3, width=64, height=48, max_rois=MAX_ROIS, n_images=4)
    mean_rois = sum(p.rois for p in payloads) / len(payloads)
    rate_rps = OVERLOAD * CAPACITY / mean_rois / 2  # requests/s per transport
    rest = HttpTarget("127.0.0.1", server.http_port, timeout_s=10)
    rpc = GrpcTarget(server.grpc_target, timeout_s=10)
    samples: list[tuple[float, float]] = []
    freeze_gc()
    stop = asyncio.Event()
    sampler = asyncio.ensure_future(sample_queue(server.http_url, stop, samples))
    t0 = time.monotonic()
    try:
        rest_out, grpc_out = await asyncio.gather(
            open_loop(rest, payloads, rate_rps, DURATION_S, max_outstanding=2048, seed=1),
            open_loop(rpc, payloads, rate_rps, DURATION_S, max_outstanding=2048, seed=2))
        last_arrival = max(o.start for o in rest_out + grpc_out)
        STALE_RETRIES.append(rest.retries)
        await asyncio.sleep(2.5)
    finally:
        stop.set()
        await sampler
        await rest.close()
        await rpc.close()
    return rest_out, grpc_out, samples, t0, last_arrival


def server_rejection_share(server: ServiceProcess, le: str) -> float:
    """Share of overload answers the server itself answered within `le` seconds (its histogram)."""
    text = httpx.get(server.http_url + "/metrics", timeout=5).text
    within = total = 0.0
    for line in text.splitlines():
        if line.startswith("pvit6d_request_duration_seconds_bucket") and 'outcome="overloaded"' in line:
            if f'le="{le}"' in line:
                within += float(line.split()[-1])
            if 'le="+Inf"' in line:
                total += float(line.split()[-1])
    return within / total if total else float("nan")


def test_three_times_capacity_for_a_minute_is_answered_and_shed(tmp_path, figures):
    env = {"PVIT6D_MAX_BATCH_ROIS": BATCH, "PVIT6D_MAX_WAIT_MS": 5, "PVIT6D_MAX_QUEUE_ROIS": 64,
           "PVIT6D_MAX_DETECTIONS": 8, "PVIT6D_WARMUP_BATCH_SIZES": "1", "STUB_SERVICE_TIME_S": SERVICE_TIME_S}
    server = ServiceProcess(tmp_path / "server.log", env, module="tests.reliability.stub_service").start()
    try:
        rest_out, grpc_out, samples, t0, last_arrival = asyncio.run(drive(server))
        share_25ms = server_rejection_share(server, "0.025")
        engine_rois = server.gauge("pvit6d_engine_rois_total")
    finally:
        rc = server.stop()
    everything = rest_out + grpc_out
    statuses = {}
    for o in everything:
        statuses[o.status] = statuses.get(o.status, 0) + 1
    t_from, t_to = t0 + WARMUP_S, last_arrival
    done = [o for o in everything if o.status == OK and t_from <= o.end <= t_to]
    goodput = sum(o.rois for o in done) / (t_to - t_from)
    offered = sum(o.rois for o in everything) / (last_arrival - t0)
    rejected_ms = [o.answer_s * 1000 for o in everything if o.status == OVERLOADED]
    ok_ms = [o.latency_s * 1000 for o in everything if o.status == OK]
    p99_rejected = percentile(rejected_ms, 99)
    zero_at = next((t for t, v in samples if t > last_arrival and v == 0), None)
    drain_s = (zero_at - last_arrival) if zero_at is not None else float("inf")
    max_queue = max(v for _, v in samples)
    retries = STALE_RETRIES[-1]
    answered = set(statuses) <= {OK, OVERLOADED} and retries == 0
    others = len(everything) - statuses.get(OK, 0) - statuses.get(OVERLOADED, 0)
    ok = answered and p99_rejected <= 20 and goodput >= 0.9 * CAPACITY and drain_s <= 2 and rc == 0
    figures.record(
        "overload", passed=ok,
        measured=f"{DURATION_S:.0f} s at {offered:.0f} RoIs/s offered ({offered / CAPACITY:.1f}x the stub's "
                 f"{CAPACITY:.0f} RoIs/s), {len(everything)} requests: {statuses.get(OK, 0)} ok, "
                 f"{statuses.get(OVERLOADED, 0)} overloaded, {others} other (errors, time-outs), {retries} "
                 f"resent on a closed keep-alive connection; "
                 f"rejections p99 {p99_rejected:.1f} ms client-side "
                 f"({share_25ms * 100:.1f} % within 25 ms server-side); goodput {goodput:.1f} RoIs/s = "
                 f"{goodput / CAPACITY:.2f}x capacity; accepted p99 {percentile(ok_ms, 99):.0f} ms; queue max "
                 f"{max_queue:.0f}, 0 again {drain_s:.2f} s after the last arrival",
        goodput_ratio=goodput / CAPACITY, rejected_p99_ms=p99_rejected, drain_s=drain_s, statuses=statuses,
        engine_rois=engine_rois)
    assert answered, (statuses, retries)
    assert statuses.get(OVERLOADED, 0) > 0 and statuses.get(OK, 0) > 0
    assert p99_rejected <= 20.0, f"rejections p99 {p99_rejected:.1f} ms"
    assert goodput >= 0.9 * CAPACITY, f"goodput {goodput:.1f} RoIs/s of {CAPACITY:.0f}"
    assert drain_s <= 2.0
    assert rc == 0
