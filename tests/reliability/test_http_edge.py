"""The HTTP edge against hostile clients (service/http_protocol.py), from outside: the server in its own
process (the stub engine, default edge settings), raw sockets and asyncio clients in this one.

- Trickling connections (slowloris): hundreds, then thousands, each sending a partial request head a
  byte a second; slow bodies at 1 kB/s. Each must be closed by the server within its deadline + 1 s
  (heads: PVIT6D_HEADER_TIMEOUT_S; bodies: PVIT6D_BODY_TIMEOUT_S plus its bytes at the least rate),
  while a good client's requests, each on a new connection, keep p99 under 1 s; afterwards the server
  holds as many sockets as before.
- Oversized, countless and malformed heads (tests/service/hostile_heads.py): each answered 4xx or
  closed, never 200, the server ready after each.
- Smuggling: Content-Length with Transfer-Encoding, both orders, with a second request hidden behind:
  400 and closed, the hidden request never answered.
- Pipelining: valid requests, then garbage, on one connection: every valid answer before the 400.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time

import httpx
import pytest

from service.settings import ServiceSettings
from tests.reliability.conftest import sized
from tests.reliability.hostile_clients import (
    GOOD_BODY,
    GoodClient,
    Trickled,
    cpu_seconds,
    exchange,
    open_sockets,
    percentile,
    raise_own_file_limit,
    statuses,
    trickle_wave,
    wait_for_sockets,
)
from tests.reliability.service_process import MIB, ServiceProcess
from tests.service.hostile_heads import HOSTILE_HEADS

pytestmark = pytest.mark.reliability

HEAD_TIMEOUT_S = ServiceSettings.model_fields["header_timeout_s"].default
BODY_TIMEOUT_S = ServiceSettings.model_fields["body_timeout_s"].default
MIN_RATE = ServiceSettings.model_fields["body_min_rate_bytes_s"].default
WAVES = (int(sized(300, 200)), int(sized(2000, 1000)))
SLOW_BODIES = 50
PARTIAL_HEAD = b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nX-Slow: "
SLOW_BODY_HEAD = (b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 1048576\r\n\r\n")


@pytest.fixture(scope="module")
def edge_server(tmp_path_factory):
    env = {"PVIT6D_WARMUP_BATCH_SIZES": "1", "STUB_SERVICE_TIME_S": "0.002", "PVIT6D_LOG_LEVEL": "warning"}
    proc = ServiceProcess(tmp_path_factory.mktemp("edge") / "server.log", env,
                          module="tests.reliability.stub_service").start()
    yield proc
    proc.stop()


def ready(server: ServiceProcess) -> bool:
    try:
        return httpx.get(server.http_url + "/healthz/ready", timeout=10).status_code == 200
    except httpx.HTTPError:
        return False


class SocketSampler:
    """The server's open sockets every 0.1 s in a thread; `peak` the most seen."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak = pid, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self.peak = max(self.peak, open_sockets(self.pid))

    def __enter__(self) -> SocketSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def summary(results: list[Trickled], deadline_of) -> dict:
    closed = [r for r in results if r.closed_at is not None]
    late = [r for r in closed if r.closed_at - r.connected_at > deadline_of(r) + 1.0]
    lifetimes = [r.closed_at - r.connected_at for r in closed]
    return {"n": len(results), "connected": sum(r.connected_at > 0 for r in results), "closed": len(closed),
            "late": len(late), "got_408": sum(r.answer.startswith(b"HTTP/1.1 408") for r in results),
            "min_s": min(lifetimes, default=float("nan")), "max_s": max(lifetimes, default=float("nan"))}


def test_trickling_connections_are_closed_at_their_deadline_while_good_clients_are_served(edge_server, figures):
    raise_own_file_limit(2 * max(WAVES) + 1024)
    pid = edge_server.pid
    assert ready(edge_server)
    baseline = wait_for_sockets(pid, 0, 1.0)
    give_up = HEAD_TIMEOUT_S + 6.0

    async def run_waves() -> tuple[list[list[Trickled]], list[Trickled]]:
        first, slow = await asyncio.gather(
            trickle_wave(edge_server.http_port, WAVES[0], PARTIAL_HEAD, 1.0, give_up),
            trickle_wave(edge_server.http_port, SLOW_BODIES, SLOW_BODY_HEAD, 0.1, BODY_TIMEOUT_S + 30.0,
                         body_bytes=100))
        second = await trickle_wave(edge_server.http_port, WAVES[1], PARTIAL_HEAD, 1.0, give_up)
        return [first, second], slow

    t0 = time.monotonic()
    with GoodClient(edge_server.http_url) as good, SocketSampler(pid) as sockets:
        waves, slow = asyncio.run(run_waves())
    seconds = time.monotonic() - t0
    after = wait_for_sockets(pid, baseline, 5.0)
    heads = [summary(w, lambda r: HEAD_TIMEOUT_S) for w in waves]
    body_deadline = lambda r: BODY_TIMEOUT_S + max(0, r.bytes_sent - len(SLOW_BODY_HEAD)) / MIN_RATE  # noqa: E731
    bodies = summary(slow, body_deadline)
    p99 = percentile(good.latencies, 99)
    ok = (all(h["closed"] == h["n"] == h["connected"] and h["late"] == 0 and h["got_408"] == h["n"] for h in heads)
          and bodies["closed"] == bodies["n"] and bodies["late"] == 0 and bodies["got_408"] == bodies["n"]
          and not good.failures and p99 < 1.0 and after <= baseline)
    waves_text = "; ".join(
        f"{h['n']} connections: {h['closed']} closed by the server {h['min_s']:.1f}-{h['max_s']:.1f} s after "
        f"connecting ({h['late']} later than {HEAD_TIMEOUT_S:g} s + 1 s), {h['got_408']} with a 408" for h in heads)
    figures.record("slowloris", passed=ok,
                   measured=f"partial heads, a byte a second, {HEAD_TIMEOUT_S:g} s deadline: {waves_text}; a good "
                            f"client meanwhile ({len(good.latencies)} POST /v1/poses, each on a new connection): "
                            f"{len(good.failures)} failed, p99 {p99 * 1000:.0f} ms; server sockets {baseline} before, "
                            f"{sockets.peak} at the most, {after} after; {seconds:.0f} s in all",
                   waves=heads, good_p99_s=p99, sockets_before=baseline, sockets_peak=sockets.peak,
                   sockets_after=after)
    figures.record("slow_body", passed=bodies["closed"] == bodies["n"] and bodies["late"] == 0
                   and bodies["got_408"] == bodies["n"],
                   measured=f"{bodies['n']} bodies at 1 kB/s (declared 1 MiB; least rate {MIN_RATE} B/s after "
                            f"{BODY_TIMEOUT_S:g} s): {bodies['closed']} closed {bodies['min_s']:.1f}-"
                            f"{bodies['max_s']:.1f} s after connecting, {bodies['late']} later than their deadline "
                            f"+ 1 s, {bodies['got_408']} with a 408", **bodies)
    for h in heads:
        assert h["connected"] == h["n"], h
        assert h["closed"] == h["n"] and h["late"] == 0, h
        assert h["got_408"] == h["n"], h
    assert bodies["closed"] == bodies["n"] and bodies["late"] == 0 and bodies["got_408"] == bodies["n"], bodies
    assert good.failures == []
    assert p99 < 1.0, f"good client p99 {p99:.3f} s"
    assert after <= baseline, f"server sockets: {baseline} before, {after} after"


def test_oversized_countless_and_malformed_heads_are_refused_and_the_server_stays_ready(edge_server, figures):
    outcomes, cpu, not_ready = {}, {}, []
    rss0 = edge_server.rss()
    edge_server.reset_peak()
    for what, data, _, code in HOSTILE_HEADS:
        c0 = cpu_seconds(edge_server.pid)
        got, answer = exchange(edge_server.http_port, data)
        cpu[what] = cpu_seconds(edge_server.pid) - c0
        outcomes[what] = (got, f'"{code}"'.encode() in answer)
        if not ready(edge_server):
            not_ready.append(what)
    peak = edge_server.peak_rss() - rss0
    served = [w for w, (got, _) in outcomes.items() if got.startswith("2")]
    bad = [w for w, (got, _) in outcomes.items() if not (got.startswith("4") or got == "closed")]
    documented = [w for (w, _, status, _), (got, has_code) in zip(HOSTILE_HEADS, outcomes.values(), strict=True)
                  if got == str(status) and has_code]
    big = "16 MiB header line"
    figures.record("hostile_heads", passed=not served and not bad and not not_ready,
                   measured=f"{len(HOSTILE_HEADS)} heads (request line to 1 MiB, header lines to 16 MiB, 10,000 "
                            f"headers, no Host, two Hosts, two Content-Lengths, NUL, bare LF, bad chunk size): "
                            f"{len(served)} answered 2xx, {len(documented)} with their documented 4xx and code, "
                            f"{sum(g == 'closed' for g, _ in outcomes.values())} closed without an answer; ready "
                            f"after each: {len(HOSTILE_HEADS) - len(not_ready)} of {len(HOSTILE_HEADS)}; {big}: "
                            f"{outcomes[big][0]}, {cpu_text(cpu[big])} of server CPU; peak RSS growth "
                            f"{peak / MIB:.1f} MiB",
                   outcomes={w: g for w, (g, _) in outcomes.items()}, cpu_s=cpu, peak_growth_mib=peak / MIB)
    assert served == [] and bad == [], outcomes
    assert not_ready == []


def cpu_text(seconds: float) -> str:
    tick = 1 / os.sysconf("SC_CLK_TCK")  # /proc counts CPU time in clock ticks
    return f"under {tick * 1000:.0f} ms" if seconds < tick else f"{seconds * 1000:.0f} ms"


SMUGGLED = b"GET /healthz/live HTTP/1.1\r\nHost: t\r\n\r\n"
SMUGGLING = [
    ("Content-Length, then Transfer-Encoding", b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json"
     b"\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n" + SMUGGLED),
    ("Transfer-Encoding, then Content-Length", b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json"
     b"\r\nTransfer-Encoding: chunked\r\nContent-Length: " + str(len(b"0\r\n\r\n") + len(SMUGGLED)).encode()
     + b"\r\n\r\n0\r\n\r\n" + SMUGGLED),
    ("Transfer-Encoding: xchunked, with Content-Length", b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Length: 5\r\n"
     b"Transfer-Encoding: xchunked\r\n\r\n0\r\n\r\n" + SMUGGLED),
]


def test_smuggling_is_refused_and_the_hidden_request_never_answered(edge_server, figures):
    got = {}
    for what, data in SMUGGLING:
        status, answer = exchange(edge_server.http_port, data)
        got[what] = (status, len(statuses(answer)))
    ok = all(status in ("400", "closed") and answers <= 1 for status, answers in got.values()) and ready(edge_server)
    figures.record("smuggling", passed=ok,
                   measured="; ".join(f"{w}: {s}, {n} answer(s) on the connection" for w, (s, n) in got.items())
                            + "; the request behind each never answered; the server ready after",
                   outcomes=got)
    assert ok, got


PIPELINES = [  # (what, requests before the garbage)
    ("GET, then garbage", [b"GET /healthz/ready HTTP/1.1\r\nHost: t\r\n\r\n"]),
    ("POST /v1/poses (through the engine), then garbage",
     [b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n"
      % len(GOOD_BODY) + GOOD_BODY]),
    ("three GETs, then garbage", [b"GET /healthz/live HTTP/1.1\r\nHost: t\r\n\r\n"] * 3),
]


def test_pipelined_valid_requests_are_answered_before_the_400(edge_server, figures):
    got = {}
    for what, requests in PIPELINES:
        _, answer = exchange(edge_server.http_port, b"".join(requests) + b"\x01GARBAGE / HTTP/1.1\r\n\r\n")
        got[what] = statuses(answer)
    want = {what: ["200"] * len(requests) + ["400"] for what, requests in PIPELINES}
    figures.record("pipelining", passed=got == want,
                   measured="; ".join(f"{w}: answers {' then '.join(s) or 'none'}" for w, s in got.items()),
                   outcomes=got)
    assert got == want


async def _echo_app(scope, receive, send) -> None:
    """A one-route ASGI app for plain uvicorn: answers 200 with the method, path and body length."""
    size = 0
    while True:
        message = await receive()
        size += len(message.get("body", b""))
        if not message.get("more_body"):
            break
    body = f"{scope['method']} {scope['path']} {size}".encode()
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"%d" % len(body))]})
    await send({"type": "http.response.body", "body": body})


CHOICE_CASES = [  # (what, bytes): what decided between the parsers
    ("Content-Length, then Transfer-Encoding, a GET behind", SMUGGLING[0][1]),
    ("Transfer-Encoding, then Content-Length, a GET behind", SMUGGLING[1][1]),
    ("1 MiB header line", b"GET / HTTP/1.1\r\nHost: t\r\nX: " + b"v" * (1 << 20) + b"\r\n\r\n"),
    ("HTTP/1.1 without Host", b"GET / HTTP/1.1\r\n\r\n"),
]


def answers(port: int, data: bytes) -> str:
    _, got = exchange(port, data, timeout_s=3.0)
    return " + ".join(statuses(got)) or "closed"


def test_the_parser_choice_on_plain_uvicorn_and_on_the_service(edge_server, figures):
    """The same requests on uvicorn with each of its parsers alone (a one-route app) and on the service (httptools
    with service/http_protocol.py): neither parser alone refuses all of them; the service must."""
    import uvicorn

    from tests.service.test_signals import free_port

    plain: dict[str, dict[str, str]] = {}
    for parser in ("h11", "httptools"):
        port = free_port()
        server = uvicorn.Server(uvicorn.Config(_echo_app, host="127.0.0.1", port=port, http=parser, lifespan="off",
                                               log_level="error", log_config=None))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        while not server.started:
            time.sleep(0.05)
        plain[parser] = {what: answers(port, data) for what, data in CHOICE_CASES}
        server.should_exit = True
        thread.join(10)
    service = {what: answers(edge_server.http_port, data) for what, data in CHOICE_CASES}
    ok = all(a.startswith("4") and "200" not in a for a in service.values())
    figures.record("parser_choice", passed=ok,
                   measured="; ".join(f"{what}: h11 {plain['h11'][what]}, httptools {plain['httptools'][what]}, "
                                      f"the service {service[what]}" for what, _ in CHOICE_CASES),
                   plain=plain, service=service)
    assert ok, service
