"""Malformed inputs at full size: >= 30 kinds and >= 600 cases per protocol from the one table of
malformed_cases.py, against `python -m service` (real model) in its own process.

Every case must get exactly its documented status and code (no 5xx / INTERNAL / UNKNOWN); after every
50 bad cases a valid request succeeds and health is good; the server's RSS grows less than 50 MiB.
"""

from __future__ import annotations

import base64
import json
from collections import Counter
from collections.abc import Callable
from typing import Any

import grpc
import httpx
import pytest

from pvit6d.client import GrpcPoseClient
from pvit6d.grpc_stubs import load_contract
from tests.reliability.conftest import sized
from tests.reliability.malformed_cases import Kind, cases_for, kinds_for
from tests.reliability.service_process import MIB
from tests.service import images
from tests.service.test_bad_inputs import Case, grpc_bytes, multipart, post_json

pytestmark = pytest.mark.reliability

N_CASES = int(sized(620, 200))
VALID_EVERY = 50
RSS_LIMIT = 50 * MIB
VALID_DETS = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}, {"obj_id": 2, "bbox": [150.0, 100.0, 50.0, 55.0]}]
VALID_IMAGE = images.png(images.scene(9))


def rest_send(url: str, case: Case, encoding: str) -> httpx.Response:
    if case.rest_send is not None:
        return case.rest_send(url)
    if encoding == "json":
        return post_json(url, json.dumps({**case.fields, "image_base64": base64.b64encode(case.image()).decode()}))
    return multipart(url, case.image(), json.dumps(case.fields))


def rest_problem(kind: Kind, case: Case, r: httpx.Response) -> str | None:
    """None if the answer is exactly the documented one, else what differs."""
    if r.status_code != kind.http:
        return f"status {r.status_code} != {kind.http}: {r.text[:200]}"
    body = r.json()
    if kind.http == 200:
        reasons = [x["reason"] for x in body["rejected"]]
        if reasons != [kind.rejected] or [p["detection"] for p in body["poses"]] != [1]:
            return f"answer {reasons} / poses {[p['detection'] for p in body['poses']]}"
        return None
    if set(body) != {"error"} or set(body["error"]) != {"code", "message"}:
        return f"error body {body}"
    if body["error"]["code"] != kind.code or not body["error"]["message"] or "Traceback" in r.text:
        return f"code {body['error']['code']!r} != {kind.code!r}"
    return None


def grpc_problem(kind: Kind, call: Callable[..., Any], raw: bytes) -> tuple[str | None, str]:
    """(what differs or None, the status name received)."""
    try:
        resp = call(raw, timeout=30)
    except grpc.RpcError as err:
        status = err.code().name
        codes = [v for k, v in (err.trailing_metadata() or ()) if k == "pvit6d-error-code"]
        if status != kind.grpc:
            return f"status {status} != {kind.grpc}: {err.details()}", status
        # an oversize message is refused by gRPC itself (no service code)
        expected = [] if kind.code in (None, "body_too_large") else [kind.code]
        if codes != expected:
            return f"codes {codes} != {kind.code!r}", status
        if not err.details() or "Traceback" in err.details():
            return "details", status
        return None, status
    if kind.grpc != "OK":
        return f"OK != {kind.grpc}", "OK"
    if [r.reason for r in resp.rejected] != [kind.rejected] or [p.detection for p in resp.poses] != [1]:
        return f"answer {[r.reason for r in resp.rejected]}", "OK"
    return None, "OK"


def check_valid_and_health(server, protocol: str) -> list[str]:
    problems = []
    for path in ("/healthz/live", "/healthz/ready"):
        if httpx.get(server.http_url + path, timeout=10).status_code != 200:
            problems.append(f"{path} not 200")
    if protocol == "rest":
        r = multipart(server.http_url, VALID_IMAGE, json.dumps({"camera": images.CAMERA, "detections": VALID_DETS}))
        if r.status_code != 200 or len(r.json()["poses"]) != 2:
            problems.append(f"valid REST request: {r.status_code}")
    else:
        with GrpcPoseClient(server.grpc_target, timeout_s=30) as rpc:
            if len(rpc.estimate(VALID_IMAGE, images.CAMERA, VALID_DETS)["poses"]) != 2:
                problems.append("valid gRPC request")
            if not (rpc.ready("") and rpc.ready("liveness")):
                problems.append("gRPC health")
    return problems


@pytest.mark.parametrize("protocol", ["rest", "grpc"])
def test_malformed_inputs_each_get_their_code_and_the_server_stays_healthy(real_server, figures, protocol):
    kinds = kinds_for(protocol)
    cases = cases_for(protocol, N_CASES, seed=7 if protocol == "rest" else 11)
    channel = grpc.insecure_channel(real_server.grpc_target,
                                    options=[("grpc.max_send_message_length", 64 * MIB)])
    call = channel.unary_unary("/pvit6d.v1.PoseEstimation/EstimatePoses", request_serializer=None,
                               response_deserializer=load_contract().EstimatePosesResponse.FromString)
    for _ in range(5):
        assert check_valid_and_health(real_server, protocol) == []
    rss0 = real_server.rss()
    problems: list[str] = []
    health_problems: list[str] = []
    server_errors = 0
    valid_checks = 0
    per_kind: Counter[str] = Counter()
    try:
        for i, (kind, case, encoding) in enumerate(cases, 1):
            per_kind[kind.name] += 1
            if protocol == "rest":
                r = rest_send(real_server.http_url, case, encoding)
                server_errors += r.status_code >= 500
                problem = rest_problem(kind, case, r)
            else:
                problem, status = grpc_problem(kind, call, grpc_bytes(case))
                server_errors += status in ("INTERNAL", "UNKNOWN")
            if problem is not None:
                problems.append(f"{kind.name} [{encoding}]: {problem}")
            if i % VALID_EVERY == 0:
                valid_checks += 1
                health_problems += check_valid_and_health(real_server, protocol)
    finally:
        channel.close()
    growth = real_server.rss() - rss0
    ok = not problems and not health_problems and server_errors == 0 and growth < RSS_LIMIT
    figures.record(f"malformed_{protocol}", passed=ok and len(kinds) >= 30 and len(cases) >= 600,
                   measured=f"{len(kinds)} kinds, {len(cases)} cases: {len(cases) - len(problems)} got exactly "
                            f"their code, {server_errors} server errors; {valid_checks} valid-request checks, "
                            f"{len(health_problems)} failed; RSS growth {growth / MIB:.1f} MiB",
                   kinds=len(kinds), cases=len(cases), mismatches=len(problems), server_errors=server_errors,
                   rss_growth_mib=growth / MIB)
    assert problems == []
    assert server_errors == 0 and health_problems == []
    assert valid_checks == len(cases) // VALID_EVERY
    assert growth < RSS_LIMIT, f"RSS grew by {growth / MIB:.1f} MiB"
    assert len(kinds) >= 30 and min(per_kind.values()) >= N_CASES // len(kinds)
    assert len(cases) >= (600 if N_CASES >= 600 else N_CASES)
