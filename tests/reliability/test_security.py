"""Auth and TLS at full size.

Auth: the server in its own process with PVIT6D_API_TOKEN, debug logging and the access log on. Every
missing, malformed, wrong or oversized token gets 401 / UNAUTHENTICATED on every protected REST route
and gRPC method (over REST, a header line over PVIT6D_MAX_HEADER_LINE_BYTES is refused first, 431);
health, metrics and docs answer without a token; the token never appears in the
server's output, in /metrics or in any answer.

TLS: certificates made by the test with openssl (tests/service/test_security.py). Mutual TLS on gRPC
accepts only client certificates of its CA; server TLS works with the right root and fails without
it; REST over TLS works; plaintext never reaches the service on a TLS port.
"""

from __future__ import annotations

import base64
import json
import ssl
from collections.abc import Callable
from typing import Any

import grpc
import httpx
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from service.settings import ServiceSettings
from tests.reliability.service_process import ServiceProcess
from tests.service import images
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator
from tests.service.test_security import certs, tls_client  # noqa: F401  (certs: a fixture)

pytestmark = pytest.mark.reliability

TOKEN = "Rel1ability-t0ken-" + "k" * 24
IMAGE = images.png(images.scene(7))
ONE = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}]
BAD_HEADERS = [  # (what, Authorization header value or None)
    ("missing", None), ("empty", ""), ("scheme only", "Bearer"), ("two spaces", "Bearer  " + TOKEN + "x"),
    ("token without scheme", TOKEN), ("Basic scheme", "Basic " + TOKEN),
    ("Basic base64", "Basic " + base64.b64encode(f"u:{TOKEN}".encode()).decode()), ("Token scheme", "Token " + TOKEN),
    ("wrong token", "Bearer wrong-token-of-some-length"), ("one character short", "Bearer " + TOKEN[:-1]),
    ("one character more", "Bearer " + TOKEN + "x"), ("case changed", "Bearer " + TOKEN.upper()),
    ("prefix of the token", "Bearer " + TOKEN[:8]), ("token twice", f"Bearer {TOKEN} {TOKEN}"),
    ("token with a comma", f"Bearer {TOKEN},x"), ("non-ASCII", "Bearer " + TOKEN[:-1] + "é"),
    ("8 KiB token", "Bearer " + "z" * 8192), ("60 KiB token", "Bearer " + "z" * 60_000),
    ("1 MiB token", "Bearer " + "z" * (1 << 20)),
]
GRPC_MAX_METADATA = 64 * 1024  # service/grpc_server.py: larger metadata is refused by gRPC itself
HEADER_LINE_LIMIT = ServiceSettings.model_fields["max_header_line_bytes"].default  # REST: longer lines are 431


def rest_routes() -> list[tuple[str, str, dict]]:
    fields = {"camera": images.CAMERA, "detections": ONE}
    files = {"image": ("i", IMAGE), "request": (None, json.dumps(fields), "application/json")}
    body = json.dumps({**fields, "image_base64": base64.b64encode(IMAGE).decode()})
    return [("POST", "/v1/poses", {"files": files}),
            ("POST", "/v1/poses", {"content": body, "headers": {"content-type": "application/json"}}),
            ("POST", "/v1/poses/render", {"files": files}), ("GET", "/v1/objects", {}), ("GET", "/v1/model", {})]


@pytest.fixture(scope="module")
def auth_server(tmp_path_factory):
    env = {"PVIT6D_API_TOKEN": TOKEN, "PVIT6D_LOG_LEVEL": "debug", "PVIT6D_ACCESS_LOG": "true",
           "PVIT6D_WARMUP_BATCH_SIZES": "1"}
    proc = ServiceProcess(tmp_path_factory.mktemp("auth") / "server.log", env,
                          module="tests.reliability.stub_service").start()
    yield proc
    proc.stop()


def grpc_calls(channel: grpc.Channel) -> list[tuple[str, Callable[[Any], Any]]]:
    """The four PoseEstimation methods as raw calls taking the metadata."""
    with GrpcPoseClient("127.0.0.1:1") as builder:  # builds messages only; never connects
        req = builder.request(IMAGE, images.CAMERA, ONE).SerializeToString()
    path = "/pvit6d.v1.PoseEstimation/"
    unary = {m: channel.unary_unary(path + m) for m in ("EstimatePoses", "RenderPoses", "ListObjects")}
    stream = channel.stream_stream(path + "StreamPoses")
    return [("EstimatePoses", lambda md: unary["EstimatePoses"](req, metadata=md, timeout=30)),
            ("RenderPoses", lambda md: unary["RenderPoses"](req, metadata=md, timeout=30)),
            ("StreamPoses", lambda md: list(stream(iter([req, req]), metadata=md, timeout=30))),
            ("ListObjects", lambda md: unary["ListObjects"](b"", metadata=md, timeout=30))]


def test_auth_refuses_every_bad_token_and_never_logs_the_good_one(auth_server, figures):
    """gRPC gets the same header values as raw metadata (those legal as metadata and under its limit)."""
    url = auth_server.http_url
    wrong_rest, answers_rest, over_line_rest = [], 0, 0
    leaked_in_answers = False
    for what, header in BAD_HEADERS:
        for method, path, kwargs in rest_routes():
            kw = dict(kwargs)
            headers = dict(kw.pop("headers", {}))
            if header is not None:
                headers["Authorization"] = header.encode("latin-1")
            r = httpx.request(method, url + path, headers=headers, timeout=30, **kw)
            answers_rest += 1
            leaked_in_answers |= TOKEN in r.text or TOKEN in str(r.headers)
            if header is not None and len("Authorization: ") + len(header.encode("latin-1")) > HEADER_LINE_LIMIT:
                over_line_rest += 1  # refused at the HTTP edge (service/http_protocol.py) before the auth check
                if (r.status_code, r.json()["error"]["code"]) != (431, "header_too_large"):
                    wrong_rest.append((what, path, r.status_code))
            elif r.status_code != 401 or r.json()["error"]["code"] != "unauthenticated" \
                    or not r.headers.get("www-authenticate", "").startswith("Bearer"):
                wrong_rest.append((what, path, r.status_code))
    wrong_grpc, answers_grpc = [], 0
    channel = grpc.insecure_channel(auth_server.grpc_target)
    for what, header in BAD_HEADERS:
        if header is not None and (len(header) > 60_000 or not (header.isascii() and header.isprintable())):
            continue  # over gRPC's metadata limit (below), or not a legal metadata value
        metadata = () if header is None else (("authorization", header),)
        for method, call in grpc_calls(channel):
            answers_grpc += 1
            try:
                call(metadata)
                wrong_grpc.append((what, method, "OK"))
            except grpc.RpcError as exc:
                leaked_in_answers |= TOKEN in (exc.details() or "")
                codes = [v for k, v in (exc.trailing_metadata() or ()) if k == "pvit6d-error-code"]
                if exc.code() != grpc.StatusCode.UNAUTHENTICATED or codes != ["unauthenticated"]:
                    wrong_grpc.append((what, method, exc.code().name))
    channel.close()
    # over gRPC's metadata limit the transport refuses the call itself, before the service sees it
    with GrpcPoseClient(auth_server.grpc_target, token="z" * (2 * GRPC_MAX_METADATA), timeout_s=30) as rpc, \
            pytest.raises(PoseServiceError) as info:
        rpc.objects()
    over_limit = info.value.status
    # the good token works; health, metrics and docs need none
    with HttpPoseClient(url, token=TOKEN) as http, GrpcPoseClient(auth_server.grpc_target, token=TOKEN) as rpc:
        good = [len(http.estimate(IMAGE, images.CAMERA, ONE)["poses"]), len(rpc.estimate(IMAGE, images.CAMERA,
                                                                                          ONE)["poses"])]
        list(rpc.stream([rpc.request(IMAGE, images.CAMERA, ONE)]))
    open_paths = {p: httpx.get(url + p, timeout=10).status_code
                  for p in ("/healthz/live", "/healthz/ready", "/v2/health/live", "/v2/health/ready", "/metrics",
                            "/docs", "/openapi.json")}
    with GrpcPoseClient(auth_server.grpc_target) as rpc:
        grpc_health = [rpc.ready(""), rpc.ready("pvit6d.v1.PoseEstimation"), rpc.ready("liveness")]
    metrics = httpx.get(url + "/metrics", timeout=10).text
    log = auth_server.log()
    in_log = TOKEN in log or TOKEN in metrics
    seen = "yes" if in_log or leaked_in_answers else "never"
    ok = (not wrong_rest and not wrong_grpc and good == [1, 1] and set(open_paths.values()) == {200}
          and all(grpc_health) and not in_log and not leaked_in_answers and over_limit == "RESOURCE_EXHAUSTED"
          and "401" in log)
    figures.record("auth", passed=ok,
                   measured=f"{len(BAD_HEADERS)} bad headers x {len(rest_routes())} REST routes = {answers_rest} "
                            f"answers, {answers_rest - len(wrong_rest)} as expected: 401, or 431 for the "
                            f"{over_line_rest} whose line is over {HEADER_LINE_LIMIT} B; {answers_grpc} gRPC calls (4 "
                            f"methods, tokens up to 60 KiB), {answers_grpc - len(wrong_grpc)} UNAUTHENTICATED "
                            f"(metadata over gRPC's 64 KiB limit: {over_limit} from gRPC itself); good token ok; 7 "
                            f"health/metrics/docs paths and gRPC health open; token in {len(log) // 1024} KiB of "
                            f"debug + access log, /metrics or answers: {seen}",
                   wrong_rest=len(wrong_rest), wrong_grpc=len(wrong_grpc))
    assert wrong_rest == []
    assert wrong_grpc == [], wrong_grpc
    assert good == [1, 1]
    assert set(open_paths.values()) == {200}, open_paths
    assert all(grpc_health)
    assert over_limit == "RESOURCE_EXHAUSTED"
    assert "401" in log  # the access log was on and saw the refusals
    assert not in_log and not leaked_in_answers


# -- TLS ---------------------------------------------------------------------------------------


def outcome(fn) -> str:
    try:
        fn()
        return "ok"
    except PoseServiceError as exc:
        return exc.status
    except (httpx.TransportError, ssl.SSLError) as exc:
        return type(exc).__name__


def test_tls_and_mutual_tls_accept_only_good_certificates_and_never_plaintext(checkpoint_dir, certs, figures):  # noqa: F811
    ca = (certs / "ca.pem").read_bytes()
    other_ca = (certs / "other_ca.pem").read_bytes()

    def grpc_with(target: str, root: bytes | None, client: str | None) -> str:
        kw = {}
        if client is not None:
            kw = {"private_key": (certs / f"{client}.key").read_bytes(),
                  "certificate_chain": (certs / f"{client}.pem").read_bytes()}
        with GrpcPoseClient(target, root_certificates=root, timeout_s=10, **kw) as rpc:
            return outcome(lambda: rpc.estimate(IMAGE, images.CAMERA, ONE))

    results: dict[str, tuple[str, str]] = {}  # case -> (got, want)
    mtls = ServerThread(server_settings(checkpoint_dir, tls_cert=certs / "server.pem", tls_key=certs / "server.key",
                                        tls_client_ca=certs / "ca.pem", http_tls=True), load=StubEstimator).start()
    try:
        t = mtls.grpc_target
        results["mTLS: client certificate of the CA"] = (grpc_with(t, ca, "client"), "ok")
        results["mTLS: client certificate of another CA"] = (grpc_with(t, ca, "stranger"), "UNAVAILABLE")
        results["mTLS: no client certificate"] = (grpc_with(t, ca, None), "UNAVAILABLE")
        results["mTLS: client not trusting the server's CA"] = (grpc_with(t, other_ca, "client"), "UNAVAILABLE")
        results["mTLS: plaintext gRPC"] = (grpc_with(t, None, None), "UNAVAILABLE")
        https = mtls.http_url.replace("http://", "https://")
        ctx = ssl.create_default_context(cafile=str(certs / "ca.pem"))
        results["REST TLS: trusted CA"] = (outcome(lambda: HttpPoseClient(https, verify=ctx).estimate(
            IMAGE, images.CAMERA, ONE)), "ok")
        untrusted = ssl.create_default_context(cafile=str(certs / "other_ca.pem"))
        results["REST TLS: untrusted server certificate"] = (outcome(lambda: HttpPoseClient(
            https, verify=untrusted).estimate(IMAGE, images.CAMERA, ONE)), "ConnectError")
        plain = outcome(lambda: HttpPoseClient(mtls.http_url, timeout_s=5).estimate(IMAGE, images.CAMERA, ONE))
        results["REST TLS: plaintext HTTP"] = ("refused" if plain != "ok" and plain != 200 else plain, "refused")
    finally:
        mtls.stop()
    tls = ServerThread(server_settings(checkpoint_dir, tls_cert=certs / "server.pem", tls_key=certs / "server.key"),
                       load=StubEstimator).start()
    try:
        results["TLS: trusted server certificate, no client certificate"] = (grpc_with(tls.grpc_target, ca, None),
                                                                            "ok")
        results["TLS: plaintext gRPC"] = (grpc_with(tls.grpc_target, None, None), "UNAVAILABLE")
        results["TLS: untrusted server certificate"] = (grpc_with(tls.grpc_target, other_ca, None), "UNAVAILABLE")
    finally:
        tls.stop()
    wrong = {k: v for k, v in results.items() if v[0] != v[1]}
    figures.record("tls", passed=not wrong,
                   measured=f"{len(results)} cases, {len(results) - len(wrong)} as expected: good certificates work "
                            f"(gRPC mTLS, gRPC TLS, REST TLS); another CA's client certificate, no client certificate, "
                            f"an untrusted server certificate and plaintext on the TLS ports all fail",
                   wrong=sorted(wrong))
    assert wrong == {}
