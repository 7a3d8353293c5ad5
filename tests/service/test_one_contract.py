"""REST and gRPC are one contract: a request written once as JSON goes to both and the answers agree.

The JSON is protobuf's JSON mapping of EstimatePosesRequest with the proto field names; REST takes it
as it is, plus the image (`image_base64`). The gRPC answer, turned into JSON the same way, equals the
REST answer field for field and type for type (ids are numbers both ways, not 64-bit strings), except
that a field REST gives as null is absent over gRPC (an unset optional field).
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from typing import Any

import grpc
import httpx
import pytest
from google.protobuf import json_format, wrappers_pb2

from pvit6d.grpc_stubs import load_contract
from service.errors import GRPC_CODE_METADATA_KEY
from tests.service import images

REQUEST = """
{"camera": {"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0},
 "detections": [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0], "score": 0.9},
                {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0]},
                {"obj_id": 99, "bbox": [10.0, 10.0, 20.0, 20.0]},
                {"obj_id": 1, "bbox": [400.0, 10.0, 30.0, 30.0]}],
 "min_confidence": 0.0, "image_id": "frame-3", "views": 1, "box_fit": true}
"""
K_CAMERA = {"K": {"values": [300.0, 0.0, 160.0, 0.0, 300.0, 120.0, 0.0, 0.0, 1.0]}}
IMAGE = images.png(images.scene(4))


@pytest.fixture(scope="module")
def channel(server: Any) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(server.grpc_target) as ch:
        yield ch


def rest_answer(server: Any, request: dict[str, Any]) -> httpx.Response:
    body = {**request, "image_base64": base64.b64encode(IMAGE).decode("ascii")}
    return httpx.post(f"{server.http_url}/v1/poses", json=body, timeout=60)


def grpc_call(channel: grpc.Channel, request: dict[str, Any]) -> dict[str, Any]:
    """EstimatePoses with the request parsed from JSON; the answer as JSON (proto field names)."""
    c = load_contract()
    msg = json_format.ParseDict(request, c.EstimatePosesRequest())
    msg.image = IMAGE
    call = channel.unary_unary(c.method_path("EstimatePoses"), request_serializer=lambda m: m.SerializeToString(),
                               response_deserializer=c.EstimatePosesResponse.FromString)
    return json_format.MessageToDict(call(msg, timeout=60), preserving_proto_field_name=True,
                                      always_print_fields_with_no_presence=True)


def without_nulls(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [without_nulls(v) for v in value]
    return value


def assert_same(rest: Any, rpc: Any, path: str = "answer") -> None:
    """Equal structure and JSON types; numbers equal to 1e-9 (both come from the same model run)."""
    assert type(rest) is type(rpc), f"{path}: {type(rest).__name__} over REST, {type(rpc).__name__} over gRPC"
    if isinstance(rest, dict):
        assert rest.keys() == rpc.keys(), f"{path}: keys {sorted(rest)} over REST, {sorted(rpc)} over gRPC"
        for k in rest:
            assert_same(rest[k], rpc[k], f"{path}.{k}")
    elif isinstance(rest, list):
        assert len(rest) == len(rpc), f"{path}: {len(rest)} items over REST, {len(rpc)} over gRPC"
        for i, (a, b) in enumerate(zip(rest, rpc, strict=True)):
            assert_same(a, b, f"{path}[{i}]")
    elif isinstance(rest, float):
        assert rest == pytest.approx(rpc, rel=1e-9, abs=1e-9), f"{path}: {rest} over REST, {rpc} over gRPC"
    else:
        assert rest == rpc, f"{path}: {rest!r} over REST, {rpc!r} over gRPC"


@pytest.mark.parametrize("camera", ["pinhole", "K"])
def test_one_json_request_gets_the_same_answer_over_rest_and_grpc(server, channel, camera):
    request = json.loads(REQUEST)
    if camera == "K":
        request["camera"] = K_CAMERA
    resp = rest_answer(server, request)
    assert resp.status_code == 200, resp.text
    rest, rpc = resp.json(), grpc_call(channel, request)
    assert [p["detection"] for p in rest["poses"]] == [0, 1]
    assert [(r["detection"], r["reason"], r["confidence"]) for r in rest["rejected"]] == [
        (2, "unknown_object", None), (3, "box_outside_image", None)]
    assert rest["timings_ms"].keys() == rpc["timings_ms"].keys()
    rest["timings_ms"] = rpc["timings_ms"] = {}
    assert_same(without_nulls(rest), rpc)


def test_the_answer_is_the_same_for_both_camera_forms_and_the_earlier_pinhole(server, channel):
    request = json.loads(REQUEST)
    by_pinhole = grpc_call(channel, request)
    by_k = grpc_call(channel, {**request, "camera": K_CAMERA})
    earlier = grpc_call(channel, {**request, "camera": {"pinhole": request["camera"]}})  # clients of the old proto
    for answer in (by_k, earlier):
        assert_same(by_pinhole["poses"], answer["poses"])


@pytest.mark.parametrize(("change", "code"), [
    ({"camera": {"fx": 300.0, "fy": 300.0, "cx": 160.0}}, "invalid_request"),
    ({"camera": {"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0, **K_CAMERA}}, "invalid_request"),
    ({"camera": {"K": {"values": [300.0, 0.0, 160.0]}}}, "invalid_intrinsics"),
    ({"views": 2}, "invalid_views"),
    ({"min_confidence": 1.5}, "invalid_min_confidence"),
])
def test_one_bad_json_request_gets_the_same_error_code_over_rest_and_grpc(server, channel, change, code):
    request = {**json.loads(REQUEST), **change}
    resp = rest_answer(server, request)
    assert resp.status_code == 400 and resp.json()["error"]["code"] == code, resp.text
    with pytest.raises(grpc.RpcError) as info:
        grpc_call(channel, request)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(info.value.trailing_metadata())[GRPC_CODE_METADATA_KEY] == code


@pytest.mark.parametrize("obj_id", [-1, 2**32])
def test_rest_refuses_ids_that_the_uint32_contract_cannot_carry(server, obj_id):
    request = json.loads(REQUEST)
    request["detections"][0]["obj_id"] = obj_id
    resp = rest_answer(server, request)
    assert resp.status_code == 400 and resp.json()["error"]["code"] == "invalid_request", resp.text
    assert "obj_id" in resp.json()["error"]["message"]


@pytest.mark.parametrize("obj_id", [0, 5, 2**31, 2**32 - 1])
def test_uint32_ids_are_wire_compatible_with_the_earlier_int64(obj_id):
    """Detection.obj_id (field 1) was int64: its bytes equal those of an int64 field 1 for ids in range."""
    c = load_contract()
    earlier = wrappers_pb2.Int64Value(value=obj_id).SerializeToString()  # int64 at field 1
    assert c.Detection(obj_id=obj_id).SerializeToString() == earlier
    assert c.Detection.FromString(earlier).obj_id == obj_id
