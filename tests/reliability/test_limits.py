"""Size limits at their edges and image bombs, against `python -m service` (real model) in its own process.

- Body size: bodies of exactly limit-1 and limit bytes are answered 200, limit+1 is refused (413
  body_too_large over REST, with a Content-Length and chunked; RESOURCE_EXHAUSTED over gRPC).
- A huge body is refused before it is read: a declared 10 GiB gets its 413 without a byte of body
  sent; an endless chunked body is cut off just past the limit; a 64 MiB gRPC message is refused
  without the server's memory growing by its size.
- Image bombs (tiny files declaring huge sizes, a zlib bomb, truncated, 16-bit, CMYK, palette, alpha):
  each gets its documented answer over both transports, none is decoded over the pixel cap, and
  the server's peak RSS grows by at most 64 MiB over the whole set.
"""

from __future__ import annotations

import base64
import io
import json
import select
import socket
import struct
import time
import zlib
from collections.abc import Callable

import grpc
import httpx
import numpy as np
import pytest
from PIL import Image

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from pvit6d.grpc_stubs import load_contract
from tests.reliability.conftest import real_server_env
from tests.reliability.malformed_cases import multipart_body
from tests.reliability.service_process import MIB, ServiceProcess
from tests.service import images
from tests.service.conftest import BODY_LIMIT
from tests.service.raw_http import post_headers_only

pytestmark = pytest.mark.reliability

PIXEL_CAP = 4_000_000
DETS = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}, {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0]}]
IMAGE = images.png(images.scene(3))


@pytest.fixture(scope="module")
def limits_server(checkpoint_dir, tmp_path_factory):
    proc = ServiceProcess(tmp_path_factory.mktemp("limits") / "server.log",
                          real_server_env(checkpoint_dir, max_image_pixels=PIXEL_CAP))
    proc.start()
    yield proc
    proc.stop()


# -- exact body sizes ---------------------------------------------------------------------------


def json_body_of_size(n: int) -> bytes:
    """A valid application/json request of exactly n bytes (padded with trailing whitespace)."""
    body = json.dumps({"camera": images.CAMERA, "detections": DETS,
                       "image_base64": base64.b64encode(IMAGE).decode(), "image_id": ""}).encode()
    assert body.endswith(b'""}')
    return body[:-2] + b"x" * (n - len(body) - 64) + b'"}' + b" " * 64


def multipart_of_size(n: int) -> tuple[bytes, str]:
    boundary = b"limitcheckboundary"

    def build(pad: int) -> bytes:
        request = json.dumps({"camera": images.CAMERA, "detections": DETS, "image_id": "y" * pad}).encode()
        return multipart_body([(b'Content-Disposition: form-data; name="image"; filename="i"', IMAGE),
                               (b'Content-Disposition: form-data; name="request"', request)], boundary)

    base = len(build(0))
    body = build(n - base)
    assert len(body) == n
    return body, "multipart/form-data; boundary=" + boundary.decode()


def post(url: str, body: bytes, content_type: str, chunked: bool = False) -> httpx.Response:
    content = (body[i:i + 65536] for i in range(0, len(body), 65536)) if chunked else body
    return httpx.post(url + "/v1/poses", content=content, headers={"content-type": content_type}, timeout=60)


def grpc_request_of_size(n: int) -> bytes:
    c = load_contract()
    msg = c.EstimatePosesRequest(image=IMAGE, camera=c.Camera(pinhole=c.Pinhole(**images.CAMERA)),
                                 detections=[c.Detection(obj_id=d["obj_id"], bbox=d["bbox"]) for d in DETS])
    msg.image_id = "z" * (n - msg.ByteSize() - 4)
    while msg.ByteSize() < n:
        msg.image_id += "z"
    while msg.ByteSize() > n:
        msg.image_id = msg.image_id[:-1]
    assert msg.ByteSize() == n
    return msg.SerializeToString()


def test_body_limit_edges_over_rest(limits_server, figures):
    url, answers = limits_server.http_url, {}
    for label, delta in (("limit-1", -1), ("limit", 0), ("limit+1", 1)):
        n = BODY_LIMIT + delta
        body, ct = multipart_of_size(n)
        answers[f"multipart {label}"] = post(url, body, ct)
        answers[f"json {label}"] = post(url, json_body_of_size(n), "application/json")
        answers[f"chunked {label}"] = post(url, json_body_of_size(n), "application/json", chunked=True)
    got = {k: (r.status_code, r.json()["error"]["code"] if r.status_code != 200 else len(r.json()["poses"]))
           for k, r in answers.items()}
    want = {k: (413, "body_too_large") if k.endswith("limit+1") else (200, 2) for k in answers}
    figures.record("body_limit_rest", passed=got == want,
                   measured=f"limit {BODY_LIMIT} B: " + ", ".join(f"{k}: {v[0]}" for k, v in got.items()))
    assert got == want


def test_message_limit_edges_over_grpc(limits_server, figures):
    got = {}
    c = load_contract()
    with grpc.insecure_channel(limits_server.grpc_target,
                               options=[("grpc.max_send_message_length", 4 * BODY_LIMIT),
                                        ("grpc.max_receive_message_length", 4 * BODY_LIMIT)]) as channel:
        call = channel.unary_unary(c.method_path("EstimatePoses"), request_serializer=None,
                                   response_deserializer=c.EstimatePosesResponse.FromString)
        for label, delta in (("limit-1", -1), ("limit", 0), ("limit+1", 1)):
            try:
                got[label] = ("OK", len(call(grpc_request_of_size(BODY_LIMIT + delta), timeout=60).poses))
            except grpc.RpcError as exc:
                got[label] = (exc.code().name, None)
    want = {"limit-1": ("OK", 2), "limit": ("OK", 2), "limit+1": ("RESOURCE_EXHAUSTED", None)}
    figures.record("body_limit_grpc", passed=got == want,
                   measured=f"limit {BODY_LIMIT} B: " + ", ".join(f"{k}: {v[0]}" for k, v in got.items()))
    assert got == want


# -- huge bodies --------------------------------------------------------------------------------


def declared_huge(port: int) -> tuple[float, str]:
    """Headers only, declaring 10 GiB: seconds to the answer, and the answer."""
    t0 = time.monotonic()
    answer = post_headers_only(port, 10737418240)
    return time.monotonic() - t0, answer


def endless_chunked(port: int, limit_bytes: int = 1 << 30) -> tuple[int, str, bool]:
    """Send a chunked body until the server answers: (bytes sent, the answer, whether the server then
    closed the connection instead of reading on)."""
    chunk = b"x" * 65536
    frame = f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n"
    sent, answer, closed = 0, b"", False
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                     b"Transfer-Encoding: chunked\r\n\r\n")
        sock.setblocking(False)
        view = memoryview(frame)
        deadline = time.monotonic() + 60
        while sent < limit_bytes and time.monotonic() < deadline:
            readable, writable, _ = select.select([sock], [sock], [], 1.0)
            if readable:
                try:
                    data = sock.recv(65536)
                except OSError:
                    closed = True
                    break
                if not data:
                    closed = True
                    break
                answer += data
                continue
            if writable and b"}}" not in answer:
                try:
                    n = sock.send(view)
                except OSError:
                    closed = True
                    break
                sent += n
                view = view[n:] or memoryview(frame)
            elif b"}}" in answer:
                break
        if b"}}" in answer and not closed:  # answered: does the server close, or read on?
            readable, _, _ = select.select([sock], [], [], 2.0)
            try:
                closed = bool(readable) and sock.recv(65536) == b""
            except OSError:
                closed = True
    return sent, answer.decode("latin-1"), closed


def test_a_huge_body_is_refused_before_it_is_read(limits_server, figures):
    rss0 = limits_server.rss()
    limits_server.reset_peak()
    seconds, declared = declared_huge(limits_server.http_port)
    sent, chunked, closed = endless_chunked(limits_server.http_port)
    with GrpcPoseClient(limits_server.grpc_target, max_message_bytes=128 * MIB, timeout_s=60) as rpc:
        t0 = time.monotonic()
        with pytest.raises(PoseServiceError) as info:
            rpc.estimate(b"\x89PNG\r\n\x1a\n" + bytes(64 * MIB), images.CAMERA, DETS)
        grpc_seconds = time.monotonic() - t0
    peak = limits_server.peak_rss() - rss0
    ok = (declared.startswith("HTTP/1.1 413") and '"body_too_large"' in declared and seconds < 1.0
          and chunked.startswith("HTTP/1.1 413") and closed and sent < 64 * MIB
          and info.value.status == "RESOURCE_EXHAUSTED"
          and peak < 64 * MIB)
    figures.record("huge_body", passed=ok,
                   measured=f"declared 10 GiB: 413 after {seconds * 1000:.0f} ms, no body sent; endless chunked: 413 "
                            f"after {sent / MIB:.1f} MiB sent (limit {BODY_LIMIT / MIB:.0f} MiB, at most 4x drained, "
                            f"+ socket buffers), "
                            f"the connection {'closed' if closed else 'left open'}; "
                            f"64 MiB gRPC message: {info.value.status} in {grpc_seconds * 1000:.0f} ms; server peak "
                            f"RSS growth {peak / MIB:.1f} MiB",
                   declared_ms=seconds * 1000, chunked_sent_mib=sent / MIB, peak_growth_mib=peak / MIB)
    assert declared.startswith("HTTP/1.1 413") and '"body_too_large"' in declared, declared
    assert seconds < 1.0
    assert chunked.startswith("HTTP/1.1 413") and '"body_too_large"' in chunked, chunked[:200]
    assert closed and sent < 64 * MIB
    assert info.value.status == "RESOURCE_EXHAUSTED"
    assert peak < 64 * MIB, f"peak RSS grew by {peak / MIB:.1f} MiB"


# -- image bombs --------------------------------------------------------------------------------


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def zlib_bomb_png(width: int, height: int) -> bytes:
    """A valid all-black RGB PNG: width*height*3 bytes of pixels in a few kilobytes."""
    raw = zlib.compress((b"\x00" + bytes(width * 3)) * height, 9)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", raw) + _chunk(b"IEND", b"")


def pil_png(mode: str, transparency: bool = False) -> bytes:
    img = Image.fromarray(images.scene(8))
    img = img.convert("P", palette=Image.Palette.ADAPTIVE, colors=32) if mode == "P" else img.convert(mode)
    out = io.BytesIO()
    img.save(out, format="PNG", **({"transparency": 0} if transparency else {}))
    return out.getvalue()


def pil_jpeg(mode: str = "RGB", progressive: bool = False) -> bytes:
    out = io.BytesIO()
    Image.fromarray(images.scene(8)).convert(mode).save(out, format="JPEG", progressive=progressive)
    return out.getvalue()


def progressive_declaring(width: int, height: int) -> bytes:
    data = bytearray(pil_jpeg(progressive=True))
    pos = 2
    while True:
        marker, length = data[pos + 1], struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if marker == 0xC2:
            data[pos + 5:pos + 9] = struct.pack(">HH", height, width)
            return bytes(data)
        pos += 2 + length


def truncated_big_png() -> bytes:
    """A 1200 x 800 noise PNG (under the cap) cut in half: decoding starts, then fails."""
    rng = np.random.default_rng(0)
    data = images.png(rng.integers(0, 255, (800, 1200, 3), dtype=np.uint8))
    return data[: len(data) // 2]


BOMBS: list[tuple[str, Callable[[], bytes], str]] = [  # (name, image, expected code or "ok")
    ("png 60000x60000", lambda: images.png_declaring(60_000, 60_000), "image_too_large"),
    ("png 2^31-1 x 1", lambda: images.png_declaring(2**31 - 1, 1), "image_too_large"),
    ("png just over the cap", lambda: images.png_declaring(4001, 1000), "image_too_large"),
    ("jpeg 65535x65535", lambda: images.jpeg_declaring(65_535, 65_535), "image_too_large"),
    ("jpeg just over the cap", lambda: images.jpeg_declaring(2001, 2000), "image_too_large"),
    ("progressive jpeg 50000x50000", lambda: progressive_declaring(50_000, 50_000), "image_too_large"),
    ("zlib bomb over the cap (5000x5000 in a few KiB)", lambda: zlib_bomb_png(5000, 5000), "image_too_large"),
    ("zlib bomb under the cap (2000x2000)", lambda: zlib_bomb_png(2000, 2000), "ok"),
    ("truncated png", images.truncated_png, "corrupt_image"),
    ("truncated big png (1200x800)", truncated_big_png, "corrupt_image"),
    ("truncated jpeg", images.truncated_jpeg, "corrupt_image"),
    ("16-bit png", images.png_16bit, "unsupported_image_mode"),
    ("cmyk jpeg", images.jpeg_cmyk, "unsupported_image_mode"),
    ("palette png", lambda: pil_png("P"), "ok"),
    ("palette png with transparency", lambda: pil_png("P", transparency=True), "ok"),
    ("rgba png", lambda: pil_png("RGBA"), "ok"),
    ("grey+alpha png", lambda: pil_png("LA"), "ok"),
    ("grey png", lambda: pil_png("L"), "ok"),
    ("grey jpeg", lambda: pil_jpeg("L"), "ok"),
    ("progressive jpeg", lambda: pil_jpeg(progressive=True), "ok"),
]


def answer_code(client, image: bytes) -> str:
    try:
        out = client.estimate(image, images.CAMERA, DETS)
    except PoseServiceError as exc:
        return f"{exc.code} ({exc.status})"
    return "ok" if len(out["poses"]) == 2 else f"{len(out['poses'])} poses"


def test_image_bombs_get_their_documented_answer_within_bounded_memory(limits_server, figures):
    bombs = [(name, make(), want) for name, make, want in BOMBS]
    with HttpPoseClient(limits_server.http_url) as http, GrpcPoseClient(limits_server.grpc_target) as rpc:
        for _ in range(3):  # warm up the decoders and the model
            assert answer_code(http, IMAGE) == "ok" and answer_code(rpc, IMAGE) == "ok"
        rss0 = limits_server.rss()
        limits_server.reset_peak()
        t0 = time.monotonic()
        got = {}
        for name, data, _ in bombs:
            got[name] = (answer_code(http, data), answer_code(rpc, data))
        seconds = time.monotonic() - t0
        peak = limits_server.peak_rss() - rss0
        assert answer_code(http, IMAGE) == "ok" and answer_code(rpc, IMAGE) == "ok"
    want = {name: (("ok", "ok") if w == "ok" else (f"{w} (400)", f"{w} (INVALID_ARGUMENT)")) for name, _, w in bombs}
    wrong = {k: v for k, v in got.items() if v != want[k]}
    figures.record("image_bombs", passed=not wrong and peak <= 64 * MIB,
                   measured=f"{len(bombs)} images x 2 transports: {2 * len(bombs) - 2 * len(wrong)} answered as "
                            f"documented ({sum(w != 'ok' for _, _, w in bombs)} refused 400, "
                            f"{sum(w == 'ok' for _, _, w in bombs)} accepted); peak RSS growth {peak / MIB:.1f} MiB "
                            f"(pixel cap {PIXEL_CAP / 1e6:.0f} MP = {PIXEL_CAP * 3 / MIB:.0f} MiB RGB); "
                            f"{seconds:.1f} s for the set",
                   peak_growth_mib=peak / MIB)
    assert wrong == {}
    assert peak <= 64 * MIB, f"peak RSS grew by {peak / MIB:.1f} MiB"
