"""Bearer token on REST and gRPC (health stays open, the token is never logged), TLS and mutual TLS on
gRPC with certificates made by the test (openssl)."""

from __future__ import annotations

import logging
import shutil
import subprocess
from pathlib import Path

import grpc
import httpx
import pytest

from pvit6d.client import GrpcPoseClient, HttpPoseClient, PoseServiceError
from tests.service import images
from tests.service.conftest import server_settings
from tests.service.server_thread import ServerThread
from tests.service.stub_estimator import StubEstimator

TOKEN = "s3cret-token-for-tests-0123456789"
IMAGE = images.png(images.scene(5))
ONE = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}]


@pytest.fixture(scope="module")
def auth_server(checkpoint_dir):
    srv = ServerThread(server_settings(checkpoint_dir, api_token=TOKEN, log_level="debug", access_log=True),
                       load=StubEstimator).start()
    yield srv
    srv.stop()


@pytest.mark.parametrize("header", [None, "", "Bearer", "Token " + TOKEN, "bearer wrong-token",
                                    "Bearer " + TOKEN + "x", "Bearer " + "x" * 8000, TOKEN])
def test_rest_refuses_missing_malformed_wrong_and_oversized_tokens(auth_server, header):
    headers = {} if header is None else {"Authorization": header}
    files = {"image": ("i", IMAGE), "request": (None, '{"camera": {"fx": 1, "fy": 1, "cx": 1, "cy": 1}, '
                                                      '"detections": []}', "application/json")}
    routes = (("POST", "/v1/poses", {"files": files}), ("POST", "/v1/poses/render", {"files": files}),
              ("GET", "/v1/objects", {}), ("GET", "/v1/model", {}))
    for method, path, kwargs in routes:
        r = httpx.request(method, auth_server.http_url + path, headers=headers, timeout=10, **kwargs)
        assert r.status_code == 401, (path, r.text)
        assert r.json()["error"]["code"] == "unauthenticated"
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert TOKEN not in r.text


def test_rest_refuses_a_token_over_the_header_line_limit_before_the_auth_check(auth_server):
    r = httpx.get(auth_server.http_url + "/v1/objects", headers={"Authorization": "Bearer " + "x" * 10_000}, timeout=10)
    assert (r.status_code, r.json()["error"]["code"]) == (431, "header_too_large")


def test_rest_accepts_the_token_and_health_metrics_docs_stay_open(auth_server):
    with HttpPoseClient(auth_server.http_url, token=TOKEN) as http:
        assert len(http.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
        assert [o["obj_id"] for o in http.objects()] == [1, 2]
    for path in ("/healthz/live", "/healthz/ready", "/v2/health/live", "/v2/health/ready", "/metrics", "/docs",
                 "/openapi.json"):
        assert httpx.get(auth_server.http_url + path).status_code == 200, path
    spec = httpx.get(auth_server.http_url + "/openapi.json").json()
    assert spec["paths"]["/v1/poses"]["post"]["security"] == [{"bearer": []}]


@pytest.mark.parametrize("token", [None, "wrong-token-but-long-enough", TOKEN[:-1], "y" * 10_000])
def test_grpc_refuses_missing_and_wrong_tokens(auth_server, token):
    with GrpcPoseClient(auth_server.grpc_target, token=token) as rpc:
        with pytest.raises(PoseServiceError) as info:
            rpc.estimate(IMAGE, images.CAMERA, ONE)
        assert (info.value.status, info.value.code) == ("UNAUTHENTICATED", "unauthenticated")
        with pytest.raises(PoseServiceError) as info:
            list(rpc.stream([rpc.request(IMAGE, images.CAMERA, ONE)]))
        assert info.value.status == "UNAUTHENTICATED"
        with pytest.raises(PoseServiceError):
            rpc.objects()
        assert rpc.ready("") and rpc.ready("liveness")  # health stays open


def test_grpc_metadata_must_be_bearer(auth_server):
    channel = grpc.insecure_channel(auth_server.grpc_target)
    call = channel.unary_unary("/pvit6d.v1.PoseEstimation/ListObjects")
    for value in (TOKEN, "Basic " + TOKEN):
        with pytest.raises(grpc.RpcError) as info:
            call(b"", metadata=(("authorization", value),), timeout=10)
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert call(b"", metadata=(("authorization", "Bearer " + TOKEN),), timeout=10)
    channel.close()


def test_grpc_accepts_the_token_and_it_is_never_logged(auth_server, caplog):
    caplog.set_level(logging.DEBUG)
    with GrpcPoseClient(auth_server.grpc_target, token=TOKEN) as rpc:
        assert len(rpc.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
        assert [a["sequence"] for a in rpc.stream([rpc.request(IMAGE, images.CAMERA, ONE)] * 2)] == [0, 1]
    with HttpPoseClient(auth_server.http_url, token=TOKEN) as http:
        http.estimate(IMAGE, images.CAMERA, ONE)
    with HttpPoseClient(auth_server.http_url, token="wrong-token-but-long-enough") as http, \
            pytest.raises(PoseServiceError):
        http.estimate(IMAGE, images.CAMERA, ONE)
    assert caplog.records  # debug logging and the access log were on
    assert all(TOKEN not in rec.getMessage() for rec in caplog.records)
    assert TOKEN not in repr(auth_server.settings) and TOKEN not in str(auth_server.settings.model_dump())


# -- TLS -------------------------------------------------------------------------------------


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_ca(d: Path, name: str) -> None:
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout",
            f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}", cwd=d)


def make_cert(d: Path, name: str, ca: str, san: str | None = None) -> None:
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", f"{name}.key",
            "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    ext = d / f"{name}.ext"
    ext.write_text(f"subjectAltName={san}\n" if san else "basicConstraints=CA:FALSE\n")
    openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", ext.name, cwd=d)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not on PATH")
    d = tmp_path_factory.mktemp("certs")
    make_ca(d, "ca")
    make_ca(d, "other_ca")
    make_cert(d, "server", "ca", san="IP:127.0.0.1,DNS:localhost")
    make_cert(d, "client", "ca")
    make_cert(d, "stranger", "other_ca")
    return d


def tls_client(srv: ServerThread, certs: Path, client: str | None) -> GrpcPoseClient:
    kw = {}
    if client is not None:
        kw = {"private_key": (certs / f"{client}.key").read_bytes(),
              "certificate_chain": (certs / f"{client}.pem").read_bytes()}
    return GrpcPoseClient(srv.grpc_target, root_certificates=(certs / "ca.pem").read_bytes(), timeout_s=10, **kw)


def test_mutual_tls_accepts_only_clients_of_its_ca_and_never_plaintext(checkpoint_dir, certs):
    settings = server_settings(checkpoint_dir, tls_cert=certs / "server.pem", tls_key=certs / "server.key",
                               tls_client_ca=certs / "ca.pem")
    srv = ServerThread(settings, load=StubEstimator).start()
    try:
        with tls_client(srv, certs, "client") as rpc:
            assert len(rpc.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
        for client in ("stranger", None):
            with tls_client(srv, certs, client) as rpc, pytest.raises(PoseServiceError) as info:
                rpc.estimate(IMAGE, images.CAMERA, ONE)
            assert info.value.status == "UNAVAILABLE"
        with GrpcPoseClient(srv.grpc_target, timeout_s=5) as plain, pytest.raises(PoseServiceError) as info:
            plain.estimate(IMAGE, images.CAMERA, ONE)
        assert info.value.status == "UNAVAILABLE"
    finally:
        srv.stop()


def test_server_tls_without_client_certificates(checkpoint_dir, certs):
    settings = server_settings(checkpoint_dir, tls_cert=certs / "server.pem", tls_key=certs / "server.key")
    srv = ServerThread(settings, load=StubEstimator).start()
    try:
        with tls_client(srv, certs, None) as rpc:
            assert len(rpc.estimate(IMAGE, images.CAMERA, ONE)["poses"]) == 1
        with GrpcPoseClient(srv.grpc_target, timeout_s=5) as plain, pytest.raises(PoseServiceError):
            plain.estimate(IMAGE, images.CAMERA, ONE)
    finally:
        srv.stop()
