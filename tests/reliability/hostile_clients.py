"""Hostile HTTP clients for the reliability suite, and what they read from the server's side: trickling
(slowloris) connections, slow bodies, raw exchanges, a good client timing its requests meanwhile,
and the server's open sockets (/proc/<pid>/fd)."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import re
import resource
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from pvit6d.client import GrpcPoseClient, PoseServiceError
from tests.service import images

GOOD_IMAGE = images.png(images.scene(3))
GOOD_DETECTIONS = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}]
GOOD_BODY = json.dumps({"camera": images.CAMERA, "detections": GOOD_DETECTIONS,
                        "image_base64": base64.b64encode(GOOD_IMAGE).decode()}).encode()


def open_sockets(pid: int) -> int:
    """Sockets the process holds open."""
    count = 0
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):  # closed meanwhile
            count += os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:")
    return count


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of the process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def raise_own_file_limit(needed: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < needed:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(needed, hard), hard))


def wait_for_sockets(pid: int, at_most: int, timeout_s: float) -> int:
    """Poll until the process holds at most `at_most` sockets (or the time passes); the last count."""
    deadline = time.monotonic() + timeout_s
    while (n := open_sockets(pid)) > at_most and time.monotonic() < deadline:
        time.sleep(0.05)
    return n


STATUS_LINE = re.compile(rb"HTTP/1\.1 (\d{3}) [^\r\n]*\r\n")


def statuses(received: bytes) -> list[str]:
    """The statuses of the answers in `received`, in order."""
    return [m.group(1).decode() for m in STATUS_LINE.finditer(received)]


def exchange(port: int, data: bytes, timeout_s: float = 10.0) -> tuple[str, bytes]:
    """Send `data` on a new connection and read until the server closes it: (outcome, what came back).
    outcome: the first answer's status ("200", "431", ...), or "closed" if nothing came back."""
    received = b""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        with contextlib.suppress(OSError):  # the server closed while we sent: its answer may still be readable
            sock.sendall(data)
        try:
            while chunk := sock.recv(65536):
                received += chunk
        except OSError:
            pass
    status = received[9:12].decode("latin-1") if received.startswith(b"HTTP/1.1 ") else "closed"
    return status, received


@dataclass
class Trickled:
    """One trickling connection, seen from the client."""

    connected_at: float = 0.0
    closed_at: float | None = None
    answer: bytes = b""
    bytes_sent: int = 0


async def trickle(port: int, head: bytes, every_s: float, give_up_s: float, out: Trickled,
                  body_bytes: int = 1) -> None:
    """Send `head`, then `body_bytes` more bytes every `every_s` until the server closes the connection (or
    `give_up_s` passes): a slowloris client when `head` is a partial request head."""
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError:
        return
    out.connected_at = time.monotonic()
    try:
        writer.write(head)
        out.bytes_sent += len(head)
        while time.monotonic() - out.connected_at < give_up_s:
            try:
                chunk = await asyncio.wait_for(reader.read(65536), timeout=every_s)
            except TimeoutError:
                writer.write(b"x" * body_bytes)
                out.bytes_sent += body_bytes
                continue
            if not chunk:
                out.closed_at = time.monotonic()
                return
            out.answer += chunk
    except OSError:
        out.closed_at = time.monotonic()
    finally:
        writer.close()


async def trickle_wave(port: int, n: int, head: bytes, every_s: float, give_up_s: float,
                       body_bytes: int = 1, connect_at_once: int = 200) -> list[Trickled]:
    """`n` trickling connections opened together (at most `connect_at_once` connecting at a time)."""
    results = [Trickled() for _ in range(n)]
    gate = asyncio.Semaphore(connect_at_once)

    async def one(r: Trickled) -> None:
        async with gate:
            task = asyncio.ensure_future(trickle(port, head, every_s, give_up_s, r, body_bytes))
            while r.connected_at == 0.0 and not task.done():
                await asyncio.sleep(0.001)
        await task

    await asyncio.gather(*(one(r) for r in results))
    return results


@dataclass
class GoodClient:
    """POST /v1/poses on a new connection every `every_s` in a thread, timing each answer."""

    url: str
    every_s: float = 0.1
    latencies: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                r = httpx.post(self.url + "/v1/poses", content=GOOD_BODY, timeout=30,
                               headers={"content-type": "application/json"})
                if r.status_code != 200 or len(r.json()["poses"]) != 1:
                    self.failures.append(f"{r.status_code} {r.text[:80]}")
            except httpx.HTTPError as exc:
                self.failures.append(f"{type(exc).__name__}: {exc}")
            self.latencies.append(time.monotonic() - t0)
            self._stop.wait(max(0.0, self.every_s - (time.monotonic() - t0)))

    def __enter__(self) -> GoodClient:
        self._thread = threading.Thread(target=self._run, name="good-client", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(60)


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


class GoodGrpc:
    """EstimatePoses every `every_s` on its own connection, in a thread, timing each answer."""

    def __init__(self, target: str, every_s: float = 0.2) -> None:
        self.target, self.every_s = target, every_s
        self.latencies: list[float] = []
        self.failures: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with GrpcPoseClient(self.target, timeout_s=30) as rpc:
            while not self._stop.is_set():
                t0 = time.monotonic()
                try:
                    if len(rpc.estimate(GOOD_IMAGE, images.CAMERA, GOOD_DETECTIONS)["poses"]) != 1:
                        self.failures.append("wrong answer")
                except PoseServiceError as exc:
                    self.failures.append(f"{exc.status} {exc.code}")
                self.latencies.append(time.monotonic() - t0)
                self._stop.wait(max(0.0, self.every_s - (time.monotonic() - t0)))

    def __enter__(self) -> GoodGrpc:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(60)
