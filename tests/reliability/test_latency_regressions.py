"""Two latency faults the overload check uncovered, kept from coming back.

- Nagle: the REST listener must be a TCP socket asyncio recognises (proto IPPROTO_TCP), or TCP_NODELAY
  is never set and every response's body waits for a delayed ACK behind its headers (~40 ms each).
- Full garbage collections: once ready, the server freezes what it has loaded (gc.freeze), or each
  full collection scans torch and the model and stalls the event loop for ~200 ms.
"""

from __future__ import annotations

import gc
import socket
import statistics
import time

import pytest

from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator

pytestmark = pytest.mark.reliability


def test_rest_answers_are_not_held_back_by_nagle(checkpoint_dir, figures):
    srv = ServerThread(server_settings(checkpoint_dir), load=StubEstimator).start()
    try:
        times = []
        with socket.create_connection(("127.0.0.1", srv.app.http_port), timeout=10) as sock:
            for _ in range(30):  # one keep-alive connection, as a load balancer or client pool would use
                t0 = time.monotonic()
                sock.sendall(b"GET /healthz/ready HTTP/1.1\r\nHost: t\r\n\r\n")
                data = b""
                while not data.endswith(b"}"):
                    data += sock.recv(65536)
                times.append(time.monotonic() - t0)
        listener = srv.app._sock
        assert listener is not None and listener.proto == socket.IPPROTO_TCP
    finally:
        srv.stop()
    median = statistics.median(times)
    figures.record("nagle", passed=median < 0.02,
                   measured=f"30 GET /healthz/ready on one connection: median {median * 1000:.1f} ms, max "
                            f"{max(times) * 1000:.1f} ms (with Nagle on: ~44 ms each)", median_ms=median * 1000)
    assert median < 0.02, f"median {median * 1000:.1f} ms"


def test_the_server_freezes_its_start_up_objects_out_of_the_collector(checkpoint_dir, figures):
    gc.unfreeze()
    srv = ServerThread(server_settings(checkpoint_dir), load=StubEstimator).start()
    try:
        deadline = time.monotonic() + 10
        while gc.get_freeze_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        frozen = gc.get_freeze_count()
    finally:
        srv.stop()
        gc.unfreeze()
    figures.record("gc_freeze", passed=frozen > 10_000,
                   measured=f"{frozen} objects frozen once ready (before: full collections of ~180-210 ms "
                            f"stalled the loop under overload, rejections p99 141 ms)", frozen=frozen)
    assert frozen > 10_000  # torch, the servers and the model are no longer scanned
