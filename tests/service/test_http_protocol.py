"""The REST protocol's limits (service/http_protocol.py), one connection at a time without sockets
(tests/service/http_harness.py): deadlines, head limits, Host, smuggling, pipelining order, the
connection cap. Deadlines are set to tens of milliseconds; the checks allow the loop a second of lag."""

from __future__ import annotations

import asyncio
import time

import pytest

from service import http_protocol
from tests.service.hostile_heads import BODY_ERRORS, HOSTILE_HEADS
from tests.service.http_harness import Connection, EchoApp, protocol_class, run

GET = b"GET /x HTTP/1.1\r\nHost: t\r\n\r\n"


def post(body: bytes) -> bytes:
    return b"POST /x HTTP/1.1\r\nHost: t\r\nContent-Length: %d\r\n\r\n" % len(body) + body


def chunked(*chunks: bytes) -> bytes:
    frames = b"".join(b"%x\r\n" % len(c) + c + b"\r\n" for c in chunks)
    return b"POST /x HTTP/1.1\r\nHost: t\r\nTransfer-Encoding: chunked\r\n\r\n" + frames + b"0\r\n\r\n"


async def closed_within(conn: Connection, seconds: float) -> float:
    """Seconds until the server closes the connection; fails past `seconds`."""
    t0 = time.monotonic()
    while not conn.transport.closed:
        assert time.monotonic() - t0 < seconds, "the connection was not closed in time"
        await asyncio.sleep(0.005)
    return time.monotonic() - t0


def test_requests_are_answered_and_the_connection_kept():
    async def go():
        conn = Connection(protocol_class())
        conn.send(GET)
        conn.send(post(b"x" * 1000))
        conn.send(chunked(b"a" * 40_000, b"b" * 30_000))
        conn.send(post(b"z" * 100_000) + GET)  # a head right behind a Content-Length body, in one read
        await conn.settle(60)
        assert conn.statuses() == [200, 200, 200, 200, 200] and not conn.transport.closed
        assert "ok 0" in conn.text() and "ok 1000" in conn.text() and "ok 70000" in conn.text()
    run(go())


def test_the_head_deadline_is_not_reset_by_trickled_bytes():
    async def go():
        conn = Connection(protocol_class(header_timeout_s=0.2))
        conn.send(b"GET /x HTTP/1.1\r\nHost: t\r\n")
        t0 = time.monotonic()
        while not conn.transport.closed and time.monotonic() - t0 < 2.0:
            conn.send(b"X")  # one byte every 10 ms, ten times faster than any per-byte timeout
            await asyncio.sleep(0.01)
        elapsed = time.monotonic() - t0
        assert conn.transport.closed and 0.15 <= elapsed < 1.2
        assert conn.statuses() == [408] and '"request_timeout"' in conn.text()
        assert conn.app.calls == 0
    run(go())


def test_an_idle_connection_is_closed_silently_at_the_head_deadline():
    async def go():
        conn = Connection(protocol_class(header_timeout_s=0.1))
        assert await closed_within(conn, 1.2) >= 0.08
        assert conn.transport.written == b""
    run(go())


def test_on_a_kept_alive_connection_the_deadline_counts_from_the_end_of_the_answer():
    async def go():
        app = EchoApp()
        app.gate.clear()
        conn = Connection(protocol_class(header_timeout_s=0.1), app)
        conn.send(GET)
        await asyncio.sleep(0.3)  # the answer takes longer than the head deadline: it is not cut
        assert not conn.transport.closed
        app.gate.set()
        await conn.settle()
        assert conn.statuses() == [200]
        answered = time.monotonic()
        await closed_within(conn, 1.2)
        assert time.monotonic() - answered >= 0.08 and conn.statuses() == [200]  # idle: closed without a 408
    run(go())


def test_a_body_slower_than_the_least_rate_is_answered_408():
    async def go():
        conn = Connection(protocol_class(body_timeout_s=0.1, body_min_rate_bytes_s=1000))
        conn.send(b"POST /x HTTP/1.1\r\nHost: t\r\nContent-Length: 100000\r\n\r\n" + b"x" * 50)
        elapsed = await closed_within(conn, 1.5)
        assert elapsed >= 0.1 + 50 / 1000 - 0.02  # its 50 bytes earned it 50 ms beyond the grace
        assert conn.statuses() == [408]
    run(go())


def test_a_body_at_the_least_rate_is_served():
    async def go():
        conn = Connection(protocol_class(body_timeout_s=0.1, body_min_rate_bytes_s=20_000))
        conn.send(b"POST /x HTTP/1.1\r\nHost: t\r\nContent-Length: 6000\r\n\r\n")
        for _ in range(20):  # 300 bytes every 10 ms: 30 kB/s, over the least rate, for 0.2 s, past the grace
            conn.send(b"y" * 300)
            await asyncio.sleep(0.01)
        await conn.settle()
        assert conn.statuses() == [200] and "ok 6000" in conn.text()
    run(go())


def test_time_the_server_does_not_read_is_not_counted_against_the_body():
    async def go():
        conn = Connection(protocol_class(body_timeout_s=0.1, body_min_rate_bytes_s=1000))
        conn.send(b"POST /x HTTP/1.1\r\nHost: t\r\nContent-Length: 10\r\n\r\n")
        await conn.settle()  # the app waits for its body
        before = conn.protocol.body_deadline()
        conn.protocol.flow.pause_reading()  # as uvicorn does when a body is not consumed
        await asyncio.sleep(0.3)
        assert conn.protocol.body_deadline() - before >= 0.29 and not conn.transport.closed
        conn.protocol.flow.resume_reading()
        conn.send(b"z" * 10)
        await conn.settle()
        assert conn.statuses() == [200]
    run(go())


@pytest.mark.parametrize("what,data,status,code", HOSTILE_HEADS, ids=[c[0] for c in HOSTILE_HEADS])
@pytest.mark.parametrize("piece", [1 << 30, 4096, 1])
def test_hostile_heads_are_refused_never_served_and_the_connection_closed(what, data, status, code, piece):
    if len(data) > 100_000 * min(piece, 64):
        data = data[:100_000 * min(piece, 64)]  # the refusal comes long before; the rest would only take time

    async def go():
        conn = Connection(protocol_class())
        fed: list[int] = []
        parser = conn.protocol.parser
        real_feed = parser.feed_data

        class Spy:  # counts the bytes the parser is given
            def __getattr__(self, name):
                return getattr(parser, name)

            def feed_data(self, d):
                fed.append(len(d))
                return real_feed(d)

        conn.protocol.parser = Spy()
        for i in range(0, len(data), piece):
            conn.send(data[i:i + piece])
        await conn.settle()
        assert conn.statuses() == [status] and f'"{code}"' in conn.text()
        assert conn.transport.eof  # the write side is closed at once; the read side lingers
        assert conn.app.calls == (what in BODY_ERRORS)  # a bad body: its request sees a disconnect
        assert sum(fed) <= 64 * 1024 + 1  # the parser never holds more than the head limit
    run(go())


def test_a_refused_connection_lingers_then_closes(monkeypatch):
    monkeypatch.setattr(http_protocol, "LINGER_S", 0.05)

    async def go():
        conn = Connection(protocol_class())
        conn.send(b"GET / HTTP/1.1\r\n\r\n")
        conn.send(b"more bytes the client was still sending")
        await conn.settle()
        assert conn.statuses() == [400] and conn.transport.eof and not conn.transport.closed
        await closed_within(conn, 1.0)
    run(go())


def test_pipelined_requests_are_answered_in_order_before_the_refusal():
    async def go():
        app = EchoApp()
        app.gate.clear()
        conn = Connection(protocol_class(), app)
        conn.send(GET + post(b"abc") + GET + b"GARBAGE\r\n\r\n")
        await conn.settle()
        assert conn.statuses() == []  # the 400 waits for the answers before it
        app.gate.set()
        await conn.settle(60)
        assert conn.statuses() == [200, 200, 200, 400]
        assert conn.text().index("ok 3") < conn.text().index("invalid_http")
    run(go())


def test_a_request_pipelined_behind_a_chunked_body_is_served_and_its_head_limited():
    async def go():
        conn = Connection(protocol_class())
        conn.send(chunked(b"a" * 100) + GET + chunked(b"b" * 20_000) + GET)
        await conn.settle(60)
        assert conn.statuses() == [200, 200, 200, 200]
        conn = Connection(protocol_class())
        conn.send(chunked(b"a" * 100) + b"GET / HTTP/1.1\r\nHost: t\r\nX: " + b"v" * 200_000 + b"\r\n\r\n")
        await conn.settle(60)
        assert conn.statuses() == [200, 431]
    run(go())


def test_connections_beyond_the_cap_are_answered_503_and_not_counted():
    async def go():
        cls = protocol_class(max_connections=3, retry_after_s=2)
        admitted = [Connection(cls) for _ in range(3)]
        over = Connection(cls)
        assert over.statuses() == [503] and '"too_many_connections"' in over.text()
        assert "retry-after: 2" in over.text() and over.transport.eof
        assert len(cls.admitted) == 3
        admitted[0].transport.close()
        await admitted[0].settle()
        again = Connection(cls)
        again.send(GET)
        await again.settle()
        assert again.statuses() == [200] and len(cls.admitted) == 3
    run(go())
