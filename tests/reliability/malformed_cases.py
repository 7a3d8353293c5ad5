"""The one table of malformed inputs: kinds of bad request, each with its expected REST status, gRPC status
and stable code, and a generator of random cases of that kind (seeded).

A kind's generator varies both the fault (which value is NaN, where a file is cut, how large an image
claims to be, which field has the wrong type, ...) and the rest of the request (camera, the good
detection, the image, the encoding), so every case differs from the others of its kind. Cases are
`tests.service.test_bad_inputs.Case` objects, sent with that module's helpers; the small table
there is the service's own check, this is the full-size one.
"""

from __future__ import annotations

import io
import json
import math
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
from PIL import Image

from pvit6d.grpc_stubs import load_contract
from tests.service import images
from tests.service.conftest import BODY_LIMIT
from tests.service.test_bad_inputs import Case, multipart, post_json

MAX_DETECTIONS = 16  # the servers of these checks run with tests/service/conftest.py's limits
MAX_QUEUE_CROPS = 64
MAX_PIXELS = 25_000_000
KNOWN_OBJECTS = (1, 2)
Rng = np.random.Generator


@dataclass(frozen=True)
class Kind:
    """One kind of bad input: expected answers and a case generator. protocols: 'both', 'rest', 'grpc'."""

    name: str
    http: int
    grpc: str
    code: str | None
    make: Callable[[Rng], Case]
    protocols: str = "both"
    rejected: str | None = None


# -- the good parts of a request ----------------------------------------------------------------


def good_box(rng: Rng) -> list[float]:
    w, h = float(rng.uniform(20, 90)), float(rng.uniform(20, 90))
    return [float(rng.uniform(0, images.WIDTH - w)), float(rng.uniform(0, images.HEIGHT - h)), w, h]


def good_camera(rng: Rng) -> dict[str, Any]:
    fx, fy = float(rng.uniform(200, 800)), float(rng.uniform(200, 800))
    cx, cy = float(rng.uniform(120, 200)), float(rng.uniform(90, 150))
    if rng.random() < 0.5:
        return {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
    return {"K": [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]}


def good_fields(rng: Rng, detections: list[dict[str, Any]] | None = None, **extra: Any) -> dict[str, Any]:
    """camera + two good detections (+ extra fields); detections=... replaces them."""
    dets = detections if detections is not None else [
        {"obj_id": int(rng.choice(KNOWN_OBJECTS)), "bbox": good_box(rng)} for _ in range(2)]
    fields: dict[str, Any] = {"camera": good_camera(rng), "detections": dets}
    if rng.random() < 0.3:
        fields["image_id"] = f"frame-{int(rng.integers(1 << 30))}"
    fields.update(extra)
    return fields


def good_image_fn(rng: Rng) -> Callable[[], bytes]:
    seed = int(rng.integers(8))
    use_jpeg = bool(rng.random() < 0.5)
    return lambda: images.jpeg(images.scene(seed)) if use_jpeg else images.png(images.scene(seed))


def first_det_with(rng: Rng, **changes: Any) -> list[dict[str, Any]]:
    """Two good detections, the first one changed (the fault), the second one good."""
    first = {"obj_id": int(rng.choice(KNOWN_OBJECTS)), "bbox": good_box(rng), **changes}
    return [first, {"obj_id": int(rng.choice(KNOWN_OBJECTS)), "bbox": good_box(rng)}]


def case(kind: Kind, rng: Rng, fields: dict[str, Any] | None = None, image: Callable[[], bytes] | None = None,
         **kw: Any) -> Case:
    return Case(kind.name, kind.http, kind.grpc, kind.code, image=image or good_image_fn(rng),
                fields=fields if fields is not None else good_fields(rng), rejected=kind.rejected, **kw)


# -- bad images ---------------------------------------------------------------------------------


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def garbled_png(rng: Rng) -> bytes:
    data = bytearray(images.png(images.scene(int(rng.integers(8)))))
    start = int(rng.integers(41, len(data) // 2))
    length = int(rng.integers(64, len(data) // 3))
    data[start:start + length] = rng.integers(0, 256, len(data[start:start + length]), dtype=np.uint8).tobytes()
    return bytes(data)


def cut(data: bytes, rng: Rng) -> bytes:
    return data[: int(len(data) * rng.uniform(0.05, 0.95))]


def other_format(rng: Rng) -> bytes:
    choice = int(rng.integers(6))
    side = int(rng.integers(4, 64))
    if choice == 5:  # random bytes with no known signature
        data = rng.integers(0, 256, int(rng.integers(1, 4096)), dtype=np.uint8).tobytes()
        return b"\x00" + data if data[:2] == b"\xff\xd8" or data[:1] == b"\x89" else data
    fmt = ("GIF", "BMP", "TIFF", "WEBP", "ICO")[choice]
    out = io.BytesIO()
    Image.new("RGB", (side, side), tuple(int(v) for v in rng.integers(0, 255, 3))).save(out, format=fmt)
    return out.getvalue()


def png_16bit(rng: Rng) -> bytes:
    import cv2

    shape = (int(rng.integers(4, 64)), int(rng.integers(4, 64))) + (() if rng.random() < 0.5 else (3,))
    ok, buf = cv2.imencode(".png", rng.integers(0, 65535, shape, dtype=np.uint16))
    assert ok
    return buf.tobytes()


def jpeg_cmyk(rng: Rng) -> bytes:
    out = io.BytesIO()
    side = int(rng.integers(8, 64))
    Image.new("CMYK", (side, side), tuple(int(v) for v in rng.integers(0, 255, 4))).save(out, format="JPEG")
    return out.getvalue()


def _jpeg_sof(data: bytes) -> int:
    """Offset of the SOF marker of a cv2/PIL-made JPEG."""
    pos = 2
    while pos < len(data):
        marker = data[pos + 1]
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            return pos
        pos += 2 + length
    raise AssertionError("no SOF marker")


def jpeg_patched(rng: Rng, precision: int | None = None, components: int | None = None) -> bytes:
    data = bytearray(images.jpeg(images.scene(int(rng.integers(8)))))
    sof = _jpeg_sof(bytes(data))
    if precision is not None:
        data[sof + 4] = precision
    if components is not None:
        data[sof + 9] = components
    return bytes(data)


def jpeg_without_frame(rng: Rng) -> bytes:
    data = images.jpeg(images.scene(int(rng.integers(8))))
    sof = _jpeg_sof(data)
    length = struct.unpack(">H", data[sof + 2:sof + 4])[0]
    return data[:sof] + data[sof + 2 + length:]


def png_declaring(width: int, height: int, colour_type: int = 2, bit_depth: int = 8) -> bytes:
    return images.png_declaring(width, height, bit_depth=bit_depth, colour_type=colour_type)


def huge_dims(rng: Rng, max_side: int) -> tuple[int, int]:
    """A size over the pixel cap (or, for PNG, a side over 65535)."""
    while True:
        w, h = int(rng.integers(1, max_side + 1)), int(rng.integers(1, max_side + 1))
        if w * h > MAX_PIXELS or max(w, h) > 65535:
            return w, h


# -- bad protobuf -------------------------------------------------------------------------------


def malformed_protobuf(rng: Rng) -> bytes:
    """Bytes that are not an EstimatePosesRequest: overlong length, bad wire type, cut varint."""
    c = load_contract()
    good = c.EstimatePosesRequest(image=b"\x89PNG" + bytes(int(rng.integers(0, 64))),
                                  camera=c.Camera(pinhole=c.Pinhole(fx=1, fy=1, cx=1, cy=1))).SerializeToString()
    prefix = good if rng.random() < 0.5 else b""
    choice = int(rng.integers(4))
    if choice == 0:  # a bytes field whose length runs past the end
        return prefix + b"\x0a" + bytes([0x80 | int(rng.integers(1, 127))]) + b"\x7f" + bytes(int(rng.integers(0, 8)))
    if choice == 1:  # wire types 6 and 7 do not exist
        return prefix + bytes([(int(rng.integers(1, 15)) << 3) | int(rng.choice([6, 7]))]) + b"\x00"
    if choice == 2:  # a varint cut in the middle (field 5 as a varint: 3 continuation bytes, then the end)
        return prefix + b"\x28" + b"\xff" * int(rng.integers(1, 9))
    return prefix + b"\x12" + b"\xff\xff\xff\xff\x0f"  # camera (field 2) declaring 4 GiB


def grpc_with_scores(fields: dict[str, Any], image: bytes) -> bytes:
    c = load_contract()
    cam = fields["camera"]
    camera = (c.Camera(K=c.Matrix3(values=[v for row in cam["K"] for v in row])) if "K" in cam
              else c.Camera(pinhole=c.Pinhole(**cam)))
    dets = [c.Detection(obj_id=d["obj_id"], bbox=d["bbox"], **({"score": d["score"]} if "score" in d else {}))
            for d in fields["detections"]]
    return c.EstimatePosesRequest(image=image, camera=camera, detections=dets).SerializeToString()


# -- REST-only wire faults ----------------------------------------------------------------------


def post_raw(url: str, body: bytes, content_type: str | None, path: str = "/v1/poses",
             headers: dict[str, str] | None = None, method: str = "POST") -> httpx.Response:
    h = dict(headers or {})
    if content_type is not None:
        h["content-type"] = content_type
    return httpx.request(method, url + path, content=body, headers=h, timeout=30)


def wrong_type_fields(rng: Rng) -> dict[str, Any]:
    fields = good_fields(rng)
    where = int(rng.integers(8))
    bad = [("1",), (True,), ([1.0],), ({},), (None,)]
    if where == 0:
        fields["camera"] = {"fx": bad[int(rng.integers(5))][0], "fy": 300.0, "cx": 160.0, "cy": 120.0}
    elif where == 1:
        fields["detections"][0]["obj_id"] = ["1", 1.5, True, None, [1]][int(rng.integers(5))]
    elif where == 2:
        fields["detections"][0]["bbox"] = ["1,2,3,4", ["a", 1.0, 2.0, 3.0], {}, 5, None][int(rng.integers(5))]
    elif where == 3:
        fields["detections"] = [{}, "x", 5, {"obj_id": 1}][int(rng.integers(4))]
    elif where == 4:
        fields["camera"] = [5, "x", [], True][int(rng.integers(4))]
    elif where == 5:
        fields["min_confidence"] = ["0.5", True, [0.5], {}][int(rng.integers(4))]
    elif where == 6:
        fields["image_id"] = [1.5, [], {}, True][int(rng.integers(4))]
    else:
        fields["camera"] = {"K": [float(v) for v in range(9)]}  # flat, not nested rows
    return fields


def missing_field_fields(rng: Rng) -> dict[str, Any]:
    fields = good_fields(rng)
    where = int(rng.integers(4))
    if where == 0:
        drop = ("fx", "fy", "cx", "cy")[int(rng.integers(4))]
        fields["camera"] = {k: v for k, v in {"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0}.items() if k != drop}
    elif where == 1:
        del fields["detections"]
    elif where == 2:
        del fields["detections"][0]["bbox"]
    else:
        del fields["detections"][0]["obj_id"]
    return fields


def unknown_field_fields(rng: Rng) -> dict[str, Any]:
    fields = good_fields(rng)
    name = "x_" + "".join(chr(int(c)) for c in rng.integers(97, 123, 6))
    where = int(rng.integers(3))
    target = fields if where == 0 else fields["detections"][0] if where == 1 else fields["camera"]
    target[name] = float(rng.uniform())
    return fields


def multipart_body(parts: list[tuple[bytes, bytes]], boundary: bytes) -> bytes:
    """parts: (header lines, data)."""
    out = b""
    for headers, data in parts:
        out += b"--" + boundary + b"\r\n" + headers + b"\r\n\r\n" + data + b"\r\n"
    return out + b"--" + boundary + b"--\r\n"


def bad_multipart(rng: Rng) -> Callable[[str], httpx.Response]:
    boundary = b"b" + bytes(rng.integers(97, 123, 16, dtype=np.uint8).tobytes())
    request = json.dumps(good_fields(rng)).encode()
    image = images.png(images.scene(int(rng.integers(8))))
    good_parts = [(b'Content-Disposition: form-data; name="image"; filename="i"', image),
                  (b'Content-Disposition: form-data; name="request"', request)]
    choice = int(rng.integers(5))
    ct = "multipart/form-data; boundary=" + boundary.decode()
    if choice == 0:  # no boundary parameter
        body, ct = multipart_body(good_parts, boundary), "multipart/form-data"
    elif choice == 1:  # a body that never uses the declared boundary
        body = b"--other\r\n" + rng.integers(32, 127, int(rng.integers(10, 500)), dtype=np.uint8).tobytes()
    elif choice == 2:  # the same part twice
        body = multipart_body([*good_parts, good_parts[1]], boundary)
    elif choice == 3:  # a part without a name
        body = multipart_body([*good_parts, (b"Content-Disposition: form-data", b"x")], boundary)
    else:  # a part without Content-Disposition
        body = multipart_body([*good_parts, (b"Content-Type: text/plain", b"x")], boundary)
    return lambda url: post_raw(url, body, ct)


def oversize_chunked(rng: Rng) -> Callable[[str], httpx.Response]:
    total = BODY_LIMIT + int(rng.integers(1, BODY_LIMIT // 2))

    def body():
        sent, chunk = 0, int(rng.integers(4096, 131072))
        while sent < total:
            n = min(chunk, total - sent)
            sent += n
            yield b" " * n

    media = "application/json" if rng.random() < 0.5 else "multipart/form-data; boundary=xyz"
    return lambda url: httpx.post(url + "/v1/poses", content=body(), headers={"content-type": media}, timeout=30)


def bad_timeout(rng: Rng) -> Callable[[str], httpx.Response]:
    value = ["soon", "-5", "0", "nan", "inf", "1e20", "", "-0.0", "12ms", "0x10"][int(rng.integers(10))]
    fields = good_fields(rng)
    image = images.png(images.scene(int(rng.integers(8))))
    return lambda url: multipart(url, image, json.dumps(fields), headers={"X-Request-Timeout-Ms": value})


def json_text_fault(rng: Rng) -> bytes:
    choice = int(rng.integers(4))
    if choice == 0:
        return b'{"camera": ' + rng.integers(97, 123, int(rng.integers(0, 40)), dtype=np.uint8).tobytes()
    if choice == 1:
        return b"[" * int(rng.integers(50_000, 200_000))  # nested past the recursion limit
    if choice == 2:
        return b'{"camera": "\xff\xfe\xfa"}'  # not UTF-8
    return b"{'camera': 1}"  # single quotes


def bad_base64(rng: Rng) -> str:
    return ["***", "abc", "%%%%", "ab cd", "YW Jj\n", "Zm9v!"][int(rng.integers(6))] * int(rng.integers(1, 4))


# -- the table ----------------------------------------------------------------------------------

I, IA = 400, "INVALID_ARGUMENT"


def _kinds() -> list[Kind]:
    k: list[Kind] = []

    def add(name: str, http: int, grpc: str, code: str | None, protocols: str = "both", rejected: str | None = None):
        def register(fn: Callable[[Kind, Rng], Case]) -> Callable[[Kind, Rng], Case]:
            holder: list[Kind] = []
            kind = Kind(name, http, grpc, code, lambda rng: fn(holder[0], rng), protocols, rejected)
            holder.append(kind)
            k.append(kind)
            return fn
        return register

    @add("garbled png", I, IA, "corrupt_image")
    def _(kd, rng): return case(kd, rng, image=lambda d=garbled_png(rng): d)

    @add("truncated png", I, IA, "corrupt_image")
    def _(kd, rng): return case(kd, rng, image=lambda d=cut(images.png(images.scene(int(rng.integers(8)))), rng): d)

    @add("truncated jpeg", I, IA, "corrupt_image")
    def _(kd, rng): return case(kd, rng, image=lambda d=cut(images.jpeg(images.scene(int(rng.integers(8)))), rng): d)

    @add("empty image", I, IA, "empty_image")
    def _(kd, rng): return case(kd, rng, image=lambda: b"")

    @add("unsupported image format", I, IA, "unsupported_image_format")
    def _(kd, rng): return case(kd, rng, image=lambda d=other_format(rng): d)

    @add("16-bit png", I, IA, "unsupported_image_mode")
    def _(kd, rng): return case(kd, rng, image=lambda d=png_16bit(rng): d)

    @add("cmyk jpeg", I, IA, "unsupported_image_mode")
    def _(kd, rng): return case(kd, rng, image=lambda d=jpeg_cmyk(rng): d)

    @add("12/16-bit jpeg", I, IA, "unsupported_image_mode")
    def _(kd, rng): return case(kd, rng, image=lambda d=jpeg_patched(rng, precision=int(rng.choice([12, 16]))): d)

    @add("jpeg with 2 components", I, IA, "unsupported_image_mode")
    def _(kd, rng): return case(kd, rng, image=lambda d=jpeg_patched(rng, components=int(rng.choice([2, 5]))): d)

    @add("png of unknown colour type", I, IA, "unsupported_image_mode")
    def _(kd, rng):
        return case(kd, rng, image=lambda d=png_declaring(16, 16, colour_type=int(rng.choice([1, 5, 7, 8]))): d)

    @add("png declaring huge dimensions", I, IA, "image_too_large")
    def _(kd, rng): return case(kd, rng, image=lambda d=png_declaring(*huge_dims(rng, (1 << 31) - 1)): d)

    @add("jpeg declaring huge dimensions", I, IA, "image_too_large")
    def _(kd, rng): return case(kd, rng, image=lambda d=images.jpeg_declaring(*huge_dims(rng, 65535)): d)

    @add("png declaring an empty size", I, IA, "corrupt_image")
    def _(kd, rng):
        w, h = (0, int(rng.integers(1, 100))) if rng.random() < 0.5 else (int(rng.integers(1, 100)), 0)
        return case(kd, rng, image=lambda d=png_declaring(w, h): d)

    @add("jpeg without a frame header", I, IA, "corrupt_image")
    def _(kd, rng): return case(kd, rng, image=lambda d=jpeg_without_frame(rng): d)

    def camera_fault(kd: Kind, rng: Rng, value: Callable[[Rng], float], positions: str = "fx fy cx cy") -> Case:
        fields = good_fields(rng)
        cam = fields["camera"]
        name = str(rng.choice(positions.split()))
        if "K" in cam:
            r, c = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}[name]
            cam["K"][r][c] = value(rng)
        else:
            cam[name] = value(rng)
        return case(kd, rng, fields)

    @add("nan intrinsics", I, IA, "invalid_intrinsics")
    def _(kd, rng): return camera_fault(kd, rng, lambda r: math.nan)

    @add("infinite intrinsics", I, IA, "invalid_intrinsics")
    def _(kd, rng): return camera_fault(kd, rng, lambda r: float(r.choice([math.inf, -math.inf])))

    @add("non-positive focal length", I, IA, "invalid_intrinsics")
    def _(kd, rng): return camera_fault(kd, rng, lambda r: -float(r.uniform(0, 1000)) * float(r.integers(2)),
                                        "fx fy")

    @add("intrinsics over 1e6", I, IA, "invalid_intrinsics")
    def _(kd, rng): return camera_fault(kd, rng, lambda r: float(10 ** r.uniform(6.1, 300)))

    @add("singular intrinsics", I, IA, "invalid_intrinsics")
    def _(kd, rng):
        f1, f2 = (float(10 ** rng.uniform(-9, -5)) for _ in range(2))
        return case(kd, rng, good_fields(rng) | {"camera": {"fx": f1, "fy": f2, "cx": 160.0, "cy": 120.0}})

    @add("K not [[fx,s,cx],[0,fy,cy],[0,0,1]]", I, IA, "invalid_intrinsics")
    def _(kd, rng):
        K = [[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]]
        r, c = [(2, 0), (2, 1), (2, 2), (1, 0)][int(rng.integers(4))]
        K[r][c] += float(rng.choice([-1, 1]) * rng.uniform(0.01, 5))
        return case(kd, rng, good_fields(rng) | {"camera": {"K": K}})

    @add("K of a wrong shape", I, IA, "invalid_intrinsics")
    def _(kd, rng):
        while True:
            r, c = int(rng.integers(1, 6)), int(rng.integers(1, 6))
            if r * c != 9:
                break
        K = rng.uniform(1, 300, (r, c)).tolist()
        return case(kd, rng, good_fields(rng) | {"camera": {"K": K}})

    def box_fault(kd: Kind, rng: Rng, box: list[float]) -> Case:
        return case(kd, rng, good_fields(rng, first_det_with(rng, bbox=box)))

    @add("zero-size box", I, IA, "invalid_box")
    def _(kd, rng):
        b = good_box(rng)
        b[2 + int(rng.integers(2))] = 0.0
        return box_fault(kd, rng, b)

    @add("negative-size box", I, IA, "invalid_box")
    def _(kd, rng):
        b = good_box(rng)
        b[2 + int(rng.integers(2))] = -float(rng.uniform(0.1, 500))
        return box_fault(kd, rng, b)

    @add("nan box", I, IA, "invalid_box")
    def _(kd, rng):
        b = good_box(rng)
        b[int(rng.integers(4))] = math.nan
        return box_fault(kd, rng, b)

    @add("infinite box", I, IA, "invalid_box")
    def _(kd, rng):
        b = good_box(rng)
        b[int(rng.integers(4))] = float(rng.choice([math.inf, -math.inf]))
        return box_fault(kd, rng, b)

    @add("box over 1e6 px", I, IA, "invalid_box")
    def _(kd, rng):
        b = good_box(rng)
        b[int(rng.integers(4))] = float(rng.choice([-1, 1]) * 10 ** rng.uniform(6.1, 300))
        return box_fault(kd, rng, b)

    @add("box of a wrong length", I, IA, "invalid_box")
    def _(kd, rng):
        n = int(rng.choice([0, 1, 2, 3, 5, 6, 8]))
        return box_fault(kd, rng, rng.uniform(1, 100, n).tolist())

    @add("too many detections", I, IA, "too_many_detections")
    def _(kd, rng):
        n = int(rng.integers(MAX_DETECTIONS + 1, 4 * MAX_DETECTIONS))
        return case(kd, rng, good_fields(rng, [{"obj_id": 1, "bbox": good_box(rng)} for _ in range(n)]))

    @add("too many crops (detections x views over the queue bound)", I, IA, "too_many_crops")
    def _(kd, rng):
        n = int(rng.integers(MAX_QUEUE_CROPS // 9 + 1, MAX_DETECTIONS + 1))  # within MAX_DETECTIONS
        return case(kd, rng, good_fields(rng, [{"obj_id": 1, "bbox": good_box(rng)} for _ in range(n)], views=9))

    @add("threshold out of [0, 1]", I, IA, "invalid_min_confidence")
    def _(kd, rng):
        v = [-float(rng.uniform(1e-6, 10)), 1 + float(rng.uniform(1e-6, 10)), math.nan, math.inf][int(rng.integers(4))]
        return case(kd, rng, good_fields(rng, min_confidence=v))

    @add("min_precision outside (0, 1)", I, IA, "invalid_min_precision")
    def _(kd, rng):
        v = [0.0, 1.0, -float(rng.uniform(1e-6, 10)), 1 + float(rng.uniform(1e-6, 10)), math.nan,
             math.inf][int(rng.integers(6))]
        return case(kd, rng, good_fields(rng, min_precision=v))

    @add("min_precision the model does not carry", I, IA, "unknown_precision")  # these servers' model: none
    def _(kd, rng): return case(kd, rng, good_fields(rng, min_precision=float(rng.uniform(0.01, 0.99))))

    @add("min_precision with min_confidence", I, IA, "conflicting_thresholds")
    def _(kd, rng):
        return case(kd, rng, good_fields(rng, min_precision=float(rng.uniform(0.01, 0.99)),
                                         min_confidence=float(rng.uniform(0, 1))))

    @add("nan detector score", I, IA, "invalid_request")
    def _(kd, rng):
        fields = good_fields(rng, first_det_with(rng, score=float(rng.choice([math.nan, math.inf, -math.inf]))))
        image = images.png(images.scene(int(rng.integers(8))))
        return case(kd, rng, fields, image=lambda: image, grpc_raw=lambda: grpc_with_scores(fields, image))

    @add("missing camera", I, IA, "invalid_request")
    def _(kd, rng):
        fields = good_fields(rng)
        del fields["camera"]
        return case(kd, rng, fields)

    @add("camera without intrinsics", I, IA, "invalid_request")
    def _(kd, rng):
        c = load_contract()
        image = images.png(images.scene(int(rng.integers(8))))
        raw = c.EstimatePosesRequest(image=image, camera=c.Camera(),
                                     detections=[c.Detection(obj_id=1, bbox=good_box(rng))]).SerializeToString()
        return case(kd, rng, good_fields(rng) | {"camera": {}}, image=lambda: image, grpc_raw=lambda: raw)

    @add("box outside the image", 200, "OK", None, rejected="box_outside_image")
    def _(kd, rng):
        w, h = float(rng.uniform(5, 100)), float(rng.uniform(5, 100))
        x, y = [(-w - float(rng.uniform(0, 500)), float(rng.uniform(0, 200))),
                (images.WIDTH + float(rng.uniform(0, 500)), float(rng.uniform(0, 200))),
                (float(rng.uniform(0, 300)), -h - float(rng.uniform(0, 500))),
                (float(rng.uniform(0, 300)), images.HEIGHT + float(rng.uniform(0, 500)))][int(rng.integers(4))]
        return box_fault(kd, rng, [x, y, w, h])

    @add("unknown obj_id", 200, "OK", None, rejected="unknown_object")
    def _(kd, rng):  # ids are uint32 in the contract
        obj = int(rng.choice([0, 3, 77, 2**31 - 1, 2**32 - 1]) if rng.random() < 0.5 else rng.integers(3, 1 << 30))
        return case(kd, rng, good_fields(rng, first_det_with(rng, obj_id=obj)))

    @add("oversize body", 413, "RESOURCE_EXHAUSTED", "body_too_large")
    def _(kd, rng):
        n = BODY_LIMIT + int(rng.integers(1, BODY_LIMIT // 2))
        return case(kd, rng, image=lambda: b"\x89PNG" + b"0" * n)

    @add("malformed protobuf", I, IA, "invalid_message", protocols="grpc")
    def _(kd, rng): return case(kd, rng, grpc_raw=lambda d=malformed_protobuf(rng): d)

    # -- REST only ----------------------------------------------------------------------------
    @add("wrong JSON types", I, IA, "invalid_request", protocols="rest")
    def _(kd, rng): return case(kd, rng, wrong_type_fields(rng))

    @add("missing JSON fields", I, IA, "invalid_request", protocols="rest")
    def _(kd, rng): return case(kd, rng, missing_field_fields(rng))

    @add("unknown JSON field", I, IA, "invalid_request", protocols="rest")
    def _(kd, rng): return case(kd, rng, unknown_field_fields(rng))

    @add("obj_id outside uint32", I, IA, "invalid_request", protocols="rest")  # gRPC cannot even send one
    def _(kd, rng):
        obj = int(rng.choice([-1, -(2**31), 2**32, 2**63 - 1]))
        return case(kd, rng, good_fields(rng, first_det_with(rng, obj_id=obj)))

    @add("multipart without the image part", I, IA, "missing_image", protocols="rest")
    def _(kd, rng):
        f = json.dumps(good_fields(rng))
        return case(kd, rng, rest_send=lambda url: multipart(url, None, f))

    @add("multipart without the request part", I, IA, "invalid_request", protocols="rest")
    def _(kd, rng):
        image = images.png(images.scene(int(rng.integers(8))))
        return case(kd, rng, rest_send=lambda url: multipart(url, image, None))

    @add("multipart with an unknown part", I, IA, "invalid_request", protocols="rest")
    def _(kd, rng):
        image, f = images.png(images.scene(int(rng.integers(8)))), json.dumps(good_fields(rng))
        name = "x" + str(int(rng.integers(1000)))
        return case(kd, rng, rest_send=lambda url: multipart(url, image, f, extra={name: (None, "1")}))

    @add("malformed multipart", I, IA, "invalid_multipart", protocols="rest")
    def _(kd, rng): return case(kd, rng, rest_send=bad_multipart(rng))

    @add("request part not JSON", I, IA, "invalid_json", protocols="rest")
    def _(kd, rng):
        image, text = images.png(images.scene(int(rng.integers(8)))), json_text_fault(rng)
        return case(kd, rng, rest_send=lambda url: multipart(url, image, text))

    @add("JSON body not JSON", I, IA, "invalid_json", protocols="rest")
    def _(kd, rng):
        body = json_text_fault(rng)
        return case(kd, rng, rest_send=lambda url: post_json(url, body))

    @add("JSON body not an object", I, IA, "invalid_request", protocols="rest")
    def _(kd, rng):
        body = [b"[1, 2]", b"3", b'"x"', b"null", b"true", b"[]"][int(rng.integers(6))]
        return case(kd, rng, rest_send=lambda url: post_json(url, body))

    @add("JSON body without image_base64", I, IA, "missing_image", protocols="rest")
    def _(kd, rng):
        body = json.dumps(good_fields(rng))
        return case(kd, rng, rest_send=lambda url: post_json(url, body))

    @add("image_base64 not base64", I, IA, "invalid_base64", protocols="rest")
    def _(kd, rng):
        body = json.dumps(good_fields(rng, image_base64=bad_base64(rng)))
        return case(kd, rng, rest_send=lambda url: post_json(url, body))

    @add("image_base64 not a string", I, IA, "invalid_request", protocols="rest")
    def _(kd, rng):
        body = json.dumps(good_fields(rng, image_base64=[12, [1], {"a": 1}, True][int(rng.integers(4))]))
        return case(kd, rng, rest_send=lambda url: post_json(url, body))

    @add("bad X-Request-Timeout-Ms", I, IA, "invalid_timeout", protocols="rest")
    def _(kd, rng): return case(kd, rng, rest_send=bad_timeout(rng))

    @add("unsupported media type", I, IA, "unsupported_media_type", protocols="rest")
    def _(kd, rng):
        media = [None, "text/plain", "application/xml", "application/x-www-form-urlencoded", "image/png",
                 "application/jsonx"][int(rng.integers(6))]
        body = json.dumps(good_fields(rng)).encode()
        return case(kd, rng, rest_send=lambda url: post_raw(url, body, media))

    @add("oversize chunked body", 413, "RESOURCE_EXHAUSTED", "body_too_large", protocols="rest")
    def _(kd, rng): return case(kd, rng, rest_send=oversize_chunked(rng))

    @add("no such route", 404, "UNIMPLEMENTED", "not_found", protocols="rest")
    def _(kd, rng):
        path = "/v1/" + "".join(chr(int(c)) for c in rng.integers(97, 123, 8))
        return case(kd, rng, rest_send=lambda url: post_raw(url, b"{}", "application/json", path=path))

    @add("method not allowed", 405, "UNIMPLEMENTED", "method_not_allowed", protocols="rest")
    def _(kd, rng):
        method, path = [("GET", "/v1/poses"), ("PUT", "/v1/poses"), ("DELETE", "/v1/poses/render"),
                        ("POST", "/v1/objects"), ("POST", "/healthz/ready")][int(rng.integers(5))]
        return case(kd, rng, rest_send=lambda url: post_raw(url, b"", None, path=path, method=method))

    return k


KINDS: list[Kind] = _kinds()


def kinds_for(protocol: str) -> list[Kind]:
    return [k for k in KINDS if k.protocols in ("both", protocol)]


def cases_for(protocol: str, n_cases: int, seed: int) -> list[tuple[Kind, Case, str]]:
    """At least `n_cases` cases, as even over the protocol's kinds as possible, shuffled:
    (kind, case, encoding); encoding: 'multipart' or 'json' for REST field cases, else ''."""
    kinds = kinds_for(protocol)
    rng = np.random.default_rng(seed)
    per_kind = -(-n_cases // len(kinds))
    out = []
    for kind in kinds:
        for _ in range(per_kind):
            c = kind.make(rng)
            encoding = ""
            if protocol == "rest" and c.rest_send is None:
                encoding = "json" if rng.random() < 0.5 else "multipart"
            out.append((kind, c, encoding))
    order = rng.permutation(len(out))
    return [out[i] for i in order]
