"""Open- and closed-loop load over REST (HTTP/1.1 keep-alive) and gRPC, with latency percentiles.

The same prepared requests (`Payload`: one image, its camera and 1 to 8 detections, as a JSON body
and as EstimatePosesRequest bytes) drive every target, so the service, its batching-off variant and
a peer (LitServe) see identical work.

- closed loop: `concurrency` workers, each sending its next request when the last one answers.
- open loop: Poisson arrivals at `rate_rps` requests/s, independent of the answers; latency is
  measured from the scheduled arrival (no coordinated omission). Requests beyond `max_outstanding`
  in flight are not sent and counted as `client_backlog` (the generator never queues unboundedly).

Every loop is bounded in time (`duration_s`) and in count (`max_requests`); every request has a
client time-out. The HTTP client is a small asyncio HTTP/1.1 client (one request per connection at
a time, idle connections reused) so the generator costs little CPU next to the server.
"""

from __future__ import annotations

import asyncio
import base64
import gc
import json
import math
import random
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

OK = "ok"
OVERLOADED = "overloaded"
TIMEOUT = "timeout"
CONNECTION_ERROR = "connection_error"
BACKLOG = "client_backlog"


@dataclass(frozen=True)
class Payload:
    """One prepared request: `rois` detections; the REST JSON body and the gRPC request bytes."""

    rois: int
    rest_body: bytes
    grpc_body: bytes


@dataclass(frozen=True)
class Outcome:
    """One answered (or failed) request. start: monotonic s (scheduled for open loops)."""

    start: float
    end: float
    status: str  # ok | overloaded | timeout | connection_error | client_backlog | <other code>
    rois: int
    sent: float = 0.0  # when the request actually went out (>= start in open loops)

    @property
    def latency_s(self) -> float:
        return self.end - self.start

    @property
    def answer_s(self) -> float:
        """From sending to the answer (excludes time the generator itself fell behind)."""
        return self.end - self.sent


def scene(seed: int, width: int = 640, height: int = 480) -> np.ndarray:
    """(H, W, 3) uint8 RGB test scene: gradients, boxes and mild noise (JPEG ~ a camera frame's size)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([x * 255 // (width - 1), y * 255 // (height - 1), np.full_like(x, int(rng.integers(255)))], -1)
    img = img.astype(np.int16)
    for _ in range(12):
        w, h = int(rng.integers(2, max(3, width // 4))), int(rng.integers(2, max(3, height // 3)))
        x0, y0 = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
        img[y0:y0 + h, x0:x0 + w] = rng.integers(0, 255, 3)
    img += rng.integers(-6, 7, img.shape, dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def make_payloads(obj_ids: Sequence[int], n: int = 64, seed: int = 0, width: int = 640, height: int = 480,
                  max_rois: int = 8, n_images: int = 8) -> list[Payload]:
    """`n` requests with 1..max_rois detections (uniform) on `n_images` distinct JPEG scenes."""
    from pvit6d.grpc_stubs import load_contract

    c = load_contract()
    rng = np.random.default_rng(seed)
    images = [jpeg(scene(seed * 100 + i, width, height)) for i in range(n_images)]
    camera = {"fx": 572.4, "fy": 573.6, "cx": width / 2, "cy": height / 2}
    out = []
    for i in range(n):
        k = int(rng.integers(1, max_rois + 1))
        dets = []
        for _ in range(k):
            w, h = float(rng.uniform(width / 16, width / 4)), float(rng.uniform(height / 12, height / 3))
            x, y = float(rng.uniform(0, width - w)), float(rng.uniform(0, height - h))
            dets.append({"obj_id": int(rng.choice(obj_ids)), "bbox": [x, y, w, h]})
        image = images[i % n_images]
        body = {"camera": camera, "detections": dets, "image_base64": base64.b64encode(image).decode()}
        msg = c.EstimatePosesRequest(image=image, camera=c.Camera(pinhole=c.Pinhole(**camera)),
                                     detections=[c.Detection(obj_id=d["obj_id"], bbox=d["bbox"]) for d in dets])
        out.append(Payload(k, json.dumps(body).encode(), msg.SerializeToString()))
    return out


# -- targets ------------------------------------------------------------------------------------


class StaleConnection(Exception):
    """A reused keep-alive connection the server had closed: nothing of an answer arrived on it."""


class HttpTarget:
    """POST `path` with a payload's JSON body over pooled HTTP/1.1 keep-alive connections.

    Like any keep-alive client it must not trust an idle connection: servers close them after their
    keep-alive time-out (uvicorn: 5 s by default). Connections idle longer than `max_idle_s` are
    dropped, and a request whose reused connection turns out closed before any byte of the answer is
    sent again once on a new connection (the server never saw it).
    """

    def __init__(self, host: str, port: int, path: str = "/v1/poses", timeout_s: float = 30.0,
                 headers: dict[str, str] | None = None, max_idle_s: float = 2.0) -> None:
        self.host, self.port, self.path, self.timeout_s = host, port, path, timeout_s
        self.max_idle_s = max_idle_s
        extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
        self._head = (f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
                      f"{extra}Content-Length: ").encode()
        self._idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter, float]] = []
        self.retries = 0  # requests sent again after a stale reused connection

    async def _connection(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter, bool]:
        """(reader, writer, reused)."""
        while self._idle:
            reader, writer, since = self._idle.pop()
            if time.monotonic() - since <= self.max_idle_s and not reader.at_eof():
                return reader, writer, True
            writer.close()
        reader, writer = await asyncio.open_connection(self.host, self.port, limit=1 << 22)
        return reader, writer, False

    async def send(self, payload: Payload) -> str:
        try:
            return await asyncio.wait_for(self._send_retrying(payload.rest_body), self.timeout_s)
        except TimeoutError:
            return TIMEOUT
        except (OSError, asyncio.IncompleteReadError, ValueError, StaleConnection):
            return CONNECTION_ERROR

    async def _send_retrying(self, body: bytes) -> str:
        try:
            return await self._send(body)
        except StaleConnection:
            self.retries += 1
            return await self._send(body, fresh=True)

    async def _send(self, body: bytes, fresh: bool = False) -> str:
        if fresh:
            reader, writer = await asyncio.open_connection(self.host, self.port, limit=1 << 22)
            reused = False
        else:
            reader, writer, reused = await self._connection()
        try:
            try:
                writer.write(self._head + str(len(body)).encode() + b"\r\n\r\n" + body)
                await writer.drain()
                head = await reader.readuntil(b"\r\n\r\n")
            except (OSError, asyncio.IncompleteReadError) as exc:
                if reused and not getattr(exc, "partial", b""):
                    raise StaleConnection() from exc
                raise
            lines = head.decode("latin-1").split("\r\n")
            status = int(lines[0].split(" ", 2)[1])
            headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
            if "content-length" in headers:
                data = await reader.readexactly(int(headers["content-length"]))
            elif headers.get("transfer-encoding", "").lower() == "chunked":
                data = await _read_chunked(reader)
            else:
                data = await reader.read()
            keep = headers.get("connection", "").lower() != "close"
        except BaseException:
            writer.close()
            raise
        if keep:
            self._idle.append((reader, writer, time.monotonic()))
        else:
            writer.close()
        return classify_http(status, data)

    async def close(self) -> None:
        for _, writer, _ in self._idle:
            writer.close()
        self._idle.clear()


async def _read_chunked(reader: asyncio.StreamReader) -> bytes:
    parts = []
    while True:
        size = int((await reader.readuntil(b"\r\n")).split(b";")[0], 16)
        if size == 0:
            await reader.readuntil(b"\r\n")
            return b"".join(parts)
        parts.append(await reader.readexactly(size))
        await reader.readexactly(2)


def classify_http(status: int, body: bytes) -> str:
    """200 -> ok; an error body's stable code (503 overloaded -> 'overloaded'); else 'http_<status>'."""
    if status == 200:
        return OK
    try:
        code = json.loads(body)["error"]["code"]
    except Exception:
        code = None
    return str(code) if code else f"http_{status}"


class GrpcTarget:
    """Unary EstimatePoses with a payload's request bytes over one grpc.aio channel."""

    def __init__(self, target: str, timeout_s: float = 30.0, method: str = "/pvit6d.v1.PoseEstimation/EstimatePoses",
                 metadata: Sequence[tuple[str, str]] = ()) -> None:
        import grpc

        self._grpc = grpc
        self.target, self.timeout_s, self.metadata = target, timeout_s, tuple(metadata)
        self._channel: Any = None
        self._method = method

    def _call(self) -> Any:
        if self._channel is None:  # created inside the running loop
            self._channel = self._grpc.aio.insecure_channel(
                self.target, options=[("grpc.max_send_message_length", 64 << 20),
                                      ("grpc.max_receive_message_length", 64 << 20)])
            self._unary = self._channel.unary_unary(self._method)
        return self._unary

    async def send(self, payload: Payload) -> str:
        grpc = self._grpc
        try:
            await self._call()(payload.grpc_body, timeout=self.timeout_s, metadata=self.metadata or None)
            return OK
        except grpc.aio.AioRpcError as exc:
            code = dict(exc.trailing_metadata() or ()).get("pvit6d-error-code")
            if code:
                return str(code)
            if exc.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                return TIMEOUT
            return f"grpc_{exc.code().name}"  # UNAVAILABLE without a service code: the connection failed

    async def close(self) -> None:
        if self._channel is not None:
            await self._channel.close()
            self._channel = None


Target = HttpTarget | GrpcTarget


# -- loops --------------------------------------------------------------------------------------


def freeze_gc() -> None:
    """Collect once and freeze what exists: the generator's own full collections (which scan every
    object of the process: torch, pytest, ...) would otherwise stall it for ~100 ms mid-run."""
    gc.collect()
    gc.freeze()


async def _timed(send: Callable[[Payload], Awaitable[str]], payload: Payload, start: float,
                 out: list[Outcome]) -> None:
    sent = time.monotonic()
    status = await send(payload)
    out.append(Outcome(start, time.monotonic(), status, payload.rois, sent))


async def closed_loop(target: Target, payloads: Sequence[Payload], concurrency: int, duration_s: float,
                      max_requests: int = 1_000_000) -> list[Outcome]:
    """`concurrency` workers send back to back for `duration_s` (or `max_requests` in all)."""
    out: list[Outcome] = []
    stop = time.monotonic() + duration_s
    counter = iter(range(max_requests))

    async def worker(offset: int) -> None:
        for i in counter:
            if time.monotonic() >= stop:
                return
            await _timed(target.send, payloads[(i + offset) % len(payloads)], time.monotonic(), out)

    await asyncio.gather(*(worker(w * 7) for w in range(concurrency)))
    return out


async def open_loop(target: Target, payloads: Sequence[Payload], rate_rps: float, duration_s: float,
                    max_outstanding: int = 512, max_requests: int = 1_000_000, seed: int = 0) -> list[Outcome]:
    """Poisson arrivals at `rate_rps` requests/s for `duration_s`; waits for the answers."""
    rng = random.Random(seed)
    out: list[Outcome] = []
    tasks: set[asyncio.Task[None]] = set()
    t0 = time.monotonic()
    next_at = t0
    for i in range(max_requests):
        next_at += rng.expovariate(rate_rps)
        if next_at - t0 >= duration_s:
            break
        delay = next_at - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        payload = payloads[i % len(payloads)]
        if len(tasks) >= max_outstanding:
            out.append(Outcome(next_at, next_at, BACKLOG, payload.rois, next_at))
            continue
        task = asyncio.ensure_future(_timed(target.send, payload, next_at, out))
        tasks.add(task)
        task.add_done_callback(tasks.discard)
    if tasks:
        await asyncio.wait(tasks)
    return out


# -- statistics ---------------------------------------------------------------------------------


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100), nearest-rank; NaN for no values."""
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q / 100 * len(s)) - 1))]


@dataclass
class Summary:
    """Figures of one load level over the measurement window [t_from, t_to] (monotonic s)."""

    requests: int
    ok: int
    rois_per_s: float  # RoIs of successful answers completed in the window, per second (goodput)
    requests_per_s: float
    p50_ms: float
    p95_ms: float
    p99_ms: float
    rejected_p99_ms: float  # overload answers, from sending to the answer
    statuses: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def summarize(outcomes: Sequence[Outcome], t_from: float, t_to: float) -> Summary:
    """Latencies and statuses of the requests started in [t_from, t_to]; throughput from the
    successes that ended in it (steady state: no edge effect from requests spanning the bounds)."""
    window = [o for o in outcomes if t_from <= o.start <= t_to]
    ok = [o for o in window if o.status == OK]
    span = max(t_to - t_from, 1e-9)
    done = [o for o in outcomes if o.status == OK and t_from <= o.end <= t_to]
    lat = [o.latency_s * 1000 for o in ok]
    rej = [o.answer_s * 1000 for o in window if o.status == OVERLOADED]
    return Summary(
        requests=len(window), ok=len(ok), rois_per_s=sum(o.rois for o in done) / span,
        requests_per_s=len(done) / span, p50_ms=percentile(lat, 50), p95_ms=percentile(lat, 95),
        p99_ms=percentile(lat, 99), rejected_p99_ms=percentile(rej, 99),
        statuses=dict(Counter(o.status for o in window)))
