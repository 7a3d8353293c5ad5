"""Every bad input of the serving issue gets its documented status and code on REST and on gRPC,
and the server stays healthy afterwards. One table: (case, REST status, gRPC status, code)."""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import grpc
import httpx
import pytest

from pvit6d.grpc_stubs import load_contract
from tests.service import images
from tests.service.conftest import BODY_LIMIT
from tests.service.raw_http import post_headers_only

GOOD_DETS = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}, {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0]}]


def good_image() -> bytes:
    return images.png(images.scene(2))


@dataclass
class Case:
    """A request given as the REST JSON fields plus the image; `rest_body`/`grpc_raw` override the wire form."""

    name: str
    http: int
    grpc: str  # gRPC status name
    code: str | None  # stable code (None: the transport's own, e.g. gRPC's message-size check)
    image: Callable[[], bytes] = good_image
    fields: dict[str, Any] = field(default_factory=lambda: {"camera": dict(images.CAMERA),
                                                            "detections": [dict(d) for d in GOOD_DETS]})
    rest_only: bool = False
    grpc_only: bool = False
    rest_send: Callable[[str], httpx.Response] | None = None  # custom REST request
    grpc_raw: Callable[[], bytes] | None = None  # custom gRPC request bytes
    rejected: str | None = None  # for 200 answers: the expected rejection reason


def with_fields(**changes: Any) -> dict[str, Any]:
    base: dict[str, Any] = {"camera": dict(images.CAMERA), "detections": [dict(d) for d in GOOD_DETS]}
    for k, v in changes.items():
        if v is None:
            base.pop(k, None)
        else:
            base[k] = v
    return base


def dets_with(bbox: Any = None, obj_id: Any = None) -> list[dict[str, Any]]:
    d = dict(GOOD_DETS[0])
    if bbox is not None:
        d["bbox"] = bbox
    if obj_id is not None:
        d["obj_id"] = obj_id
    return [d, dict(GOOD_DETS[1])]


def multipart(url: str, image: bytes | None, request: str | None, extra: dict[str, Any] | None = None,
              headers: dict[str, str] | None = None) -> httpx.Response:
    files: dict[str, Any] = {}
    if image is not None:
        files["image"] = ("img", image, "application/octet-stream")
    if request is not None:
        files["request"] = (None, request, "application/json")
    files.update(extra or {})
    return httpx.post(url + "/v1/poses", files=files, headers=headers, timeout=30)


def post_json(url: str, body: str | bytes, headers: dict[str, str] | None = None) -> httpx.Response:
    return httpx.post(url + "/v1/poses", content=body, headers={"content-type": "application/json", **(headers or {})},
                      timeout=30)


def oversize_chunked(url: str) -> httpx.Response:
    def body():
        chunk = b"x" * 65536
        for _ in range(BODY_LIMIT // len(chunk) + 4):
            yield chunk
    return httpx.post(url + "/v1/poses", content=body(), headers={"content-type": "application/json"}, timeout=30)


def malformed_protobuf() -> bytes:
    return b"\x0a\xff\xff\xff\xff\x0f"  # field 1 (bytes) declaring a length far beyond the message


CASES = [
    Case("corrupt image", 400, "INVALID_ARGUMENT", "corrupt_image", image=images.corrupt_png),
    Case("truncated png", 400, "INVALID_ARGUMENT", "corrupt_image", image=images.truncated_png),
    Case("truncated jpeg", 400, "INVALID_ARGUMENT", "corrupt_image", image=images.truncated_jpeg),
    Case("empty image", 400, "INVALID_ARGUMENT", "empty_image", image=lambda: b""),
    Case("unsupported format gif", 400, "INVALID_ARGUMENT", "unsupported_image_format", image=images.gif),
    Case("unsupported format bmp", 400, "INVALID_ARGUMENT", "unsupported_image_format", image=images.bmp),
    Case("16-bit png", 400, "INVALID_ARGUMENT", "unsupported_image_mode", image=images.png_16bit),
    Case("cmyk jpeg", 400, "INVALID_ARGUMENT", "unsupported_image_mode", image=images.jpeg_cmyk),
    Case("huge declared png", 400, "INVALID_ARGUMENT", "image_too_large",
         image=lambda: images.png_declaring(60_000, 60_000)),
    Case("huge declared jpeg", 400, "INVALID_ARGUMENT", "image_too_large",
         image=lambda: images.jpeg_declaring(65_000, 65_000)),
    Case("nan intrinsics", 400, "INVALID_ARGUMENT", "invalid_intrinsics",
         fields=with_fields(camera={**images.CAMERA, "fx": math.nan})),
    Case("inf intrinsics", 400, "INVALID_ARGUMENT", "invalid_intrinsics",
         fields=with_fields(camera={"K": [[300.0, 0.0, 160.0], [0.0, math.inf, 120.0], [0.0, 0.0, 1.0]]})),
    Case("singular intrinsics", 400, "INVALID_ARGUMENT", "invalid_intrinsics",
         fields=with_fields(camera={"K": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]})),
    Case("zero focal length", 400, "INVALID_ARGUMENT", "invalid_intrinsics",
         fields=with_fields(camera={**images.CAMERA, "fy": 0.0})),
    Case("K with a wrong last row", 400, "INVALID_ARGUMENT", "invalid_intrinsics",
         fields=with_fields(camera={"K": [[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 0.0]]})),
    Case("K of wrong shape", 400, "INVALID_ARGUMENT", "invalid_intrinsics",
         fields=with_fields(camera={"K": [[300.0, 0.0], [0.0, 300.0]]})),
    Case("zero box", 400, "INVALID_ARGUMENT", "invalid_box", fields=with_fields(detections=dets_with([10, 10, 0, 20]))),
    Case("negative box", 400, "INVALID_ARGUMENT", "invalid_box",
         fields=with_fields(detections=dets_with([10, 10, 20, -5]))),
    Case("nan box", 400, "INVALID_ARGUMENT", "invalid_box",
         fields=with_fields(detections=dets_with([10, math.nan, 20, 20]))),
    Case("huge box", 400, "INVALID_ARGUMENT", "invalid_box",
         fields=with_fields(detections=dets_with([10, 10, 1e300, 20]))),
    Case("huge focal length", 400, "INVALID_ARGUMENT", "invalid_intrinsics",
         fields=with_fields(camera={**images.CAMERA, "fx": 1e200})),
    Case("box of three numbers", 400, "INVALID_ARGUMENT", "invalid_box",
         fields=with_fields(detections=dets_with([10, 10, 20]))),
    Case("box outside the image", 200, "OK", None, rejected="box_outside_image",
         fields=with_fields(detections=dets_with([-500, -500, 100, 100]))),
    Case("unknown obj_id", 200, "OK", None, rejected="unknown_object",
         fields=with_fields(detections=dets_with(obj_id=77))),
    Case("too many detections", 400, "INVALID_ARGUMENT", "too_many_detections",
         fields=with_fields(detections=[dict(GOOD_DETS[0]) for _ in range(17)])),
    Case("threshold out of range", 400, "INVALID_ARGUMENT", "invalid_min_confidence",
         fields=with_fields(min_confidence=1.5)),
    Case("views not a crop count", 400, "INVALID_ARGUMENT", "invalid_views", fields=with_fields(views=4)),
    Case("min_precision outside (0, 1)", 400, "INVALID_ARGUMENT", "invalid_min_precision",
         fields=with_fields(min_precision=1.0)),
    Case("min_precision the model does not carry", 400, "INVALID_ARGUMENT", "unknown_precision",  # uncalibrated
         fields=with_fields(min_precision=0.9)),
    Case("min_precision with min_confidence", 400, "INVALID_ARGUMENT", "conflicting_thresholds",
         fields=with_fields(min_precision=0.9, min_confidence=0.5)),
    Case("min_precision as a string", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(min_precision="0.9")),
    Case("more crops than the queue holds", 400, "INVALID_ARGUMENT", "too_many_crops",  # 8 x 9 = 72 > 64
         fields=with_fields(detections=[dict(GOOD_DETS[0]) for _ in range(8)], views=9)),
    Case("box_fit as a string", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(box_fit="yes")),
    Case("missing camera", 400, "INVALID_ARGUMENT", "invalid_request", fields=with_fields(camera=None)),
    Case("camera without cy", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(camera={"fx": 1.0, "fy": 1.0, "cx": 1.0})),
    Case("missing detections", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(detections=None)),
    Case("detection without bbox", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(detections=[{"obj_id": 1}])),
    Case("obj_id as a string", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(detections=[{"obj_id": "1", "bbox": [1, 2, 3, 4]}])),
    Case("bbox as a string", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(detections=[{"obj_id": 1, "bbox": "1,2,3,4"}])),
    Case("camera as a number", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(camera=5)),
    Case("detections as an object", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(detections={"obj_id": 1})),
    Case("fx as a boolean", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(camera={**images.CAMERA, "fx": True})),
    Case("unknown field", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         fields=with_fields(min_confidance=0.5)),
    Case("missing image part", 400, "INVALID_ARGUMENT", "missing_image", rest_only=True,
         rest_send=lambda url: multipart(url, None, json.dumps(with_fields()))),
    Case("missing request part", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         rest_send=lambda url: multipart(url, good_image(), None)),
    Case("request part not json", 400, "INVALID_ARGUMENT", "invalid_json", rest_only=True,
         rest_send=lambda url: multipart(url, good_image(), "{camera: nope")),
    Case("json body not json", 400, "INVALID_ARGUMENT", "invalid_json", rest_only=True,
         rest_send=lambda url: post_json(url, b"{\"camera\": ")),
    Case("json body is a list", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         rest_send=lambda url: post_json(url, b"[1, 2]")),
    Case("json body without image", 400, "INVALID_ARGUMENT", "missing_image", rest_only=True,
         rest_send=lambda url: post_json(url, json.dumps(with_fields()))),
    Case("image_base64 not base64", 400, "INVALID_ARGUMENT", "invalid_base64", rest_only=True,
         rest_send=lambda url: post_json(url, json.dumps({**with_fields(), "image_base64": "***"}))),
    Case("image_base64 a number", 400, "INVALID_ARGUMENT", "invalid_request", rest_only=True,
         rest_send=lambda url: post_json(url, json.dumps({**with_fields(), "image_base64": 12}))),
    Case("bad timeout header", 400, "INVALID_ARGUMENT", "invalid_timeout", rest_only=True,
         rest_send=lambda url: multipart(url, good_image(), json.dumps(with_fields()),
                                         headers={"X-Request-Timeout-Ms": "soon"})),
    Case("multipart without boundary", 400, "INVALID_ARGUMENT", "invalid_multipart", rest_only=True,
         rest_send=lambda url: httpx.post(url + "/v1/poses", content=b"abc",
                                          headers={"content-type": "multipart/form-data"})),
    Case("oversize body", 413, "RESOURCE_EXHAUSTED", "body_too_large", image=lambda: b"\x89PNG" + b"0" * BODY_LIMIT),
    Case("oversize chunked body", 413, "RESOURCE_EXHAUSTED", "body_too_large", rest_only=True,
         rest_send=oversize_chunked),
    Case("malformed protobuf", 400, "INVALID_ARGUMENT", "invalid_message", grpc_only=True, grpc_raw=malformed_protobuf),
    Case("camera without intrinsics", 400, "INVALID_ARGUMENT", "invalid_request", grpc_only=True,
         grpc_raw=lambda: load_contract().EstimatePosesRequest(image=good_image(),
                                                               camera=load_contract().Camera()).SerializeToString()),
]


def grpc_bytes(case: Case) -> bytes:
    if case.grpc_raw is not None:
        return case.grpc_raw()
    c = load_contract()
    f = case.fields
    kwargs: dict[str, Any] = {"image": case.image()}
    if "camera" in f:
        cam = f["camera"]
        if "K" in cam:
            kwargs["camera"] = c.Camera(K=c.Matrix3(values=[v for row in cam["K"] for v in row]))
        else:
            kwargs["camera"] = c.Camera(pinhole=c.Pinhole(**cam))
    kwargs["detections"] = [c.Detection(obj_id=d["obj_id"], bbox=d["bbox"]) for d in f.get("detections", [])]
    for key in ("min_confidence", "min_precision", "views"):
        if key in f:
            kwargs[key] = f[key]
    return c.EstimatePosesRequest(**kwargs).SerializeToString()


def rest_response(case: Case, url: str) -> httpx.Response:
    if case.rest_send is not None:
        return case.rest_send(url)
    return multipart(url, case.image(), json.dumps(case.fields))


def check_answer(case: Case, body: dict[str, Any]) -> None:
    assert case.rejected is not None
    assert [r["reason"] for r in body["rejected"]] == [case.rejected]
    assert [p["detection"] for p in body["poses"]] == [1]


@pytest.mark.parametrize("case", [c for c in CASES if not c.grpc_only], ids=lambda c: c.name)
def test_rest_bad_input(server, case):
    r = rest_response(case, server.http_url)
    assert r.status_code == case.http, r.text
    if case.http == 200:
        check_answer(case, r.json())
        return
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}
    assert body["error"]["code"] == case.code
    assert body["error"]["message"] and "Traceback" not in r.text


def test_rest_json_transport_gives_the_same_codes(server):
    """The application/json form of the field cases answers exactly like multipart."""
    for case in CASES:
        if case.rest_send is not None or case.grpc_only or case.name.startswith("oversize"):
            continue
        body = {**case.fields, "image_base64": base64.b64encode(case.image()).decode()}
        r = post_json(server.http_url, json.dumps(body))
        assert r.status_code == case.http, (case.name, r.text)
        if case.http == 200:
            check_answer(case, r.json())
        else:
            assert r.json()["error"]["code"] == case.code, case.name


@pytest.fixture(scope="module")
def estimate_raw(server):
    channel = grpc.insecure_channel(server.grpc_target)
    yield channel.unary_unary("/pvit6d.v1.PoseEstimation/EstimatePoses", request_serializer=None,
                              response_deserializer=load_contract().EstimatePosesResponse.FromString)
    channel.close()


@pytest.mark.parametrize("case", [c for c in CASES if not c.rest_only], ids=lambda c: c.name)
def test_grpc_bad_input(estimate_raw, case):
    if case.grpc == "OK":
        resp = estimate_raw(grpc_bytes(case), timeout=30)
        assert [r.reason for r in resp.rejected] == [case.rejected]
        assert [p.detection for p in resp.poses] == [1]
        return
    with pytest.raises(grpc.RpcError) as info:
        estimate_raw(grpc_bytes(case), timeout=30)
    err = info.value
    assert err.code().name == case.grpc, err.details()
    codes = [v for k, v in (err.trailing_metadata() or ()) if k == "pvit6d-error-code"]
    if case.name == "oversize body":
        assert codes == []  # refused by gRPC itself, before the service sees it
        assert "larger than max" in err.details()
    else:
        assert codes == [case.code] and err.details() and "Traceback" not in err.details()


def test_a_huge_declared_body_is_refused_before_it_is_sent(server):
    """Only the headers go out: the 413 comes back without the server waiting for the body."""
    text = post_headers_only(server.app.http_port, 100000000000, host="test")
    assert text.startswith("HTTP/1.1 413") and '"code":"body_too_large"' in text, text


def test_the_server_stays_healthy_after_the_bad_inputs(server, estimate_raw):
    for path in ("/healthz/live", "/healthz/ready"):
        assert httpx.get(server.http_url + path).status_code == 200
    r = multipart(server.http_url, good_image(), json.dumps(with_fields()))
    assert r.status_code == 200 and len(r.json()["poses"]) == 2
    ok = estimate_raw(grpc_bytes(Case("good", 200, "OK", None)), timeout=30)
    assert len(ok.poses) == 2
    assert server.app.batcher.load == 0 and server.app.service.inflight == 0
