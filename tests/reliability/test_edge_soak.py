"""A soak of good traffic beside hostile clients, against the server in its own process (stub engine,
default edge settings), 3 minutes (30 s with PVIT6D_RELIABILITY_QUICK=1).

Good: POST /v1/poses every 0.1 s, each on a new connection, and gRPC EstimatePoses every 0.2 s. Hostile,
all the while: waves of 100 connections trickling a request head (each wave until the server closes
them), and one hostile or malformed head (tests/service/hostile_heads.py, those under 2 MiB) or a
pipeline ending in garbage every 0.5 s. Every good call must succeed; every trickler be closed within
the head deadline + 1 s; no hostile head answered 2xx; the server's RSS, sampled every 5 s, grows by
less than 32 MiB from the end of the first wave (its warm-up) to the end; its sockets are back to their
baseline at the end.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time

import pytest

from service.settings import ServiceSettings
from tests.reliability.conftest import sized
from tests.reliability.hostile_clients import (
    GoodClient,
    GoodGrpc,
    exchange,
    percentile,
    raise_own_file_limit,
    trickle_wave,
    wait_for_sockets,
)
from tests.reliability.service_process import MIB, ServiceProcess
from tests.service.hostile_heads import HOSTILE_HEADS

pytestmark = pytest.mark.reliability

SOAK_S = sized(180.0, 30.0)
WAVE = 100
HEAD_TIMEOUT_S = ServiceSettings.model_fields["header_timeout_s"].default
PARTIAL_HEAD = b"GET /healthz/ready HTTP/1.1\r\nHost: t\r\nX-Slow: "
PIPELINE = b"GET /healthz/live HTTP/1.1\r\nHost: t\r\n\r\n\x01GARBAGE\r\n\r\n"
WARM_S = HEAD_TIMEOUT_S + 5.0
HEADS = [(what, data) for what, data, _, _ in HOSTILE_HEADS if len(data) < 2 * MIB] + [("pipeline", PIPELINE)]


@pytest.fixture(scope="module")
def soak_server(tmp_path_factory):
    env = {"PVIT6D_WARMUP_BATCH_SIZES": "1", "STUB_SERVICE_TIME_S": "0.002"}
    proc = ServiceProcess(tmp_path_factory.mktemp("soak") / "server.log", env,
                          module="tests.reliability.stub_service").start()
    yield proc
    proc.stop()


class RssSampler:
    def __init__(self, server: ServiceProcess, every_s: float = 5.0) -> None:
        self.server, self.every_s = server, every_s
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        while True:
            self.samples.append((time.monotonic() - t0, self.server.rss()))
            if self._stop.wait(self.every_s):
                return

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


async def hostile(port: int, until: float) -> dict[str, int]:
    counts = {"waves": 0, "tricklers": 0, "closed_in_time": 0, "heads": 0, "heads_2xx": 0, "pipelines_in_order": 0,
              "pipelines": 0}
    cases = itertools.cycle(HEADS)
    while time.monotonic() < until:
        wave = asyncio.ensure_future(trickle_wave(port, WAVE, PARTIAL_HEAD, 1.0, HEAD_TIMEOUT_S + 6.0))
        while not wave.done():
            what, data = next(cases)
            status, answer = await asyncio.to_thread(exchange, port, data)
            counts["heads"] += 1
            counts["heads_2xx"] += status.startswith("2") and what != "pipeline"
            if what == "pipeline":
                counts["pipelines"] += 1
                counts["pipelines_in_order"] += answer.find(b"HTTP/1.1 200") < answer.find(b"HTTP/1.1 400") \
                    and answer.startswith(b"HTTP/1.1 200")
            await asyncio.sleep(0.5)
        results = wave.result()
        counts["waves"] += 1
        counts["tricklers"] += len(results)
        counts["closed_in_time"] += sum(r.closed_at is not None and r.closed_at - r.connected_at <= HEAD_TIMEOUT_S + 1
                                        for r in results)
    return counts


def test_good_traffic_beside_hostile_clients_for_minutes(soak_server, figures):
    raise_own_file_limit(4 * WAVE + 1024)
    pid = soak_server.pid
    baseline = wait_for_sockets(pid, 0, 1.0)
    t0 = time.monotonic()
    with RssSampler(soak_server) as rss, GoodClient(soak_server.http_url) as rest, \
            GoodGrpc(soak_server.grpc_target) as rpc:
        counts = asyncio.run(hostile(soak_server.http_port, time.monotonic() + SOAK_S))
    seconds = time.monotonic() - t0
    after = wait_for_sockets(pid, baseline, 5.0)
    first, last = rss.samples[0][1], rss.samples[-1][1]
    warm = next(r for t, r in rss.samples if t >= WARM_S)  # after the first wave: the allocations of warm-up done
    growth = last - warm
    peak = max(r for _, r in rss.samples)
    good = rest.latencies + rpc.latencies
    failures = rest.failures + rpc.failures
    p99 = percentile(good, 99)
    ok = (not failures and counts["closed_in_time"] == counts["tricklers"] and counts["heads_2xx"] == 0
          and counts["pipelines_in_order"] == counts["pipelines"] and growth < 32 * MIB and after <= baseline)
    figures.record("edge_soak", passed=ok,
                   measured=f"{seconds:.0f} s: good calls {len(good) - len(failures)} of {len(good)} ok "
                            f"({len(rest.latencies)} REST on new connections, {len(rpc.latencies)} gRPC), p99 "
                            f"{p99 * 1000:.0f} ms; beside {counts['waves']} waves of {WAVE} trickling connections "
                            f"({counts['closed_in_time']} of {counts['tricklers']} closed within {HEAD_TIMEOUT_S:g} s "
                            f"+ 1 s), {counts['heads']} hostile heads and pipelines ({counts['heads_2xx']} answered "
                            f"2xx; {counts['pipelines_in_order']} of {counts['pipelines']} pipelines answered 200 "
                            f"before 400); RSS sampled every 5 s: {first / MIB:.0f} MiB at the start, "
                            f"{warm / MIB:.0f} MiB after the first wave ({WARM_S:.0f} s), {peak / MIB:.0f} MiB at "
                            f"the most, {last / MIB:.0f} MiB at the end ({growth / MIB:+.1f} MiB since the first "
                            f"wave); server sockets {baseline} before, {after} after",
                   rss_samples_mib=[round(r / MIB, 1) for _, r in rss.samples], growth_mib=growth / MIB,
                   good_p99_s=p99, **counts)
    assert failures == []
    assert counts["closed_in_time"] == counts["tricklers"], counts
    assert counts["heads_2xx"] == 0 and counts["pipelines_in_order"] == counts["pipelines"], counts
    assert growth < 32 * MIB, f"RSS grew by {growth / MIB:.1f} MiB"
    assert after <= baseline
