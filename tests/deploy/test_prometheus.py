"""A real Prometheus (Debian's package) with deploy/prometheus/prometheus.yml scrapes a test server
(issue 6, "Must show"): the committed file passes promtool; the test runs Prometheus with that file,
only its target rewritten to the server's 127.0.0.1 port and its intervals shortened; after a few
REST and gRPC requests, /api/v1/query returns the request-duration histogram buckets, and every
query of the Grafana dashboard evaluates there (the main panels with data)."""

from __future__ import annotations

import copy
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from pvit6d.client import GrpcPoseClient, HttpPoseClient
from tests.deploy import dashboard
from tests.deploy.conftest import DEPLOY, DETECTIONS, free_port
from tests.service import images

CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
COMPOSE_TARGET = "pvit6d:8000"
N_EACH = 3  # pose requests per transport
PANELS_WITH_DATA = ("request rate", "latency", "rois per second", "batch size", "queue depth",
                    "rejected requests", "pose confidence")


def tool(name: str) -> str:
    found = shutil.which(name) or (f"/usr/bin/{name}" if Path(f"/usr/bin/{name}").is_file() else None)
    assert found, f"{name} not found: install Debian's prometheus package (the Makefile's system-deps does)"
    return found


def scrape_config_for(config: dict[str, Any], target: str) -> dict[str, Any]:
    """The committed config with its one target replaced and 1 s intervals."""
    out = copy.deepcopy(config)
    out["global"].update({"scrape_interval": "1s", "scrape_timeout": "1s", "evaluation_interval": "1s"})
    [job] = out["scrape_configs"]
    [static] = job["static_configs"]
    assert static["targets"] == [COMPOSE_TARGET], static
    static["targets"] = [target]
    return out


def test_the_committed_config_is_valid_and_scrapes_the_compose_service():
    proc = subprocess.run([tool("promtool"), "check", "config", str(CONFIG)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    config = yaml.safe_load(CONFIG.read_text())
    [job] = config["scrape_configs"]
    assert job["metrics_path"] == "/metrics" and job["static_configs"][0]["targets"] == [COMPOSE_TARGET]
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    host, port = COMPOSE_TARGET.split(":")
    assert host in compose["services"] and f"{port}:{port}" in compose["services"][host]["ports"]
    assert "./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro" in \
        compose["services"]["prometheus"]["volumes"]
    # the alerting rules: rule_files is relative to the config file, and compose mounts rules/ beside it
    assert config["rule_files"] == ["rules/*.yml"] and sorted((CONFIG.parent / "rules").glob("*.yml"))
    assert "./prometheus/rules:/etc/prometheus/rules:ro" in compose["services"]["prometheus"]["volumes"]


def query(base: str, expr: str) -> list[dict[str, Any]]:
    answer = httpx.get(base + "/api/v1/query", params={"query": expr}, timeout=10)
    body = answer.json()
    assert answer.status_code == 200 and body["status"] == "success", f"{expr}: {answer.text}"
    return body["data"]["result"]


def wait_for(base: str, expr: str, predicate, timeout: float = 30.0) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout
    while True:
        result = query(base, expr)
        if predicate(result):
            return result
        assert time.monotonic() < deadline, f"{expr}: still {result}"
        time.sleep(0.25)


@pytest.fixture(scope="module")
def prometheus(deploy_server, tmp_path_factory) -> Iterator[str]:
    """A Prometheus on 127.0.0.1 scraping deploy_server, after some traffic; yields its URL."""
    root = tmp_path_factory.mktemp("prometheus")
    config = root / "prometheus.yml"
    target = deploy_server.http_url.removeprefix("http://")
    config.write_text(yaml.safe_dump(scrape_config_for(yaml.safe_load(CONFIG.read_text()), target)))
    shutil.copytree(CONFIG.parent / "rules", root / "rules")  # as compose mounts them beside the config
    check = subprocess.run([tool("promtool"), "check", "config", str(config)], capture_output=True, text=True,
                           timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    port = free_port()
    log = open(root / "prometheus.log", "wb")  # noqa: SIM115 (closed at teardown)
    proc = subprocess.Popen([tool("prometheus"), f"--config.file={config}", f"--storage.tsdb.path={root / 'data'}",
                             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
                            stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, (root / "prometheus.log").read_text()
            try:
                if httpx.get(base + "/-/ready", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "Prometheus did not become ready"
            time.sleep(0.2)
        wait_for(base, 'up{job="pvit6d"}', lambda r: r and r[0]["value"][1] == "1")
        ok_series = query(base, 'pvit6d_request_duration_seconds_count{outcome="ok"}')
        ok_before = sum(float(s["value"][1]) for s in ok_series)

        image = images.png(images.scene(5))
        with HttpPoseClient(deploy_server.http_url) as http, GrpcPoseClient(deploy_server.grpc_target) as rpc:
            for _ in range(N_EACH):
                http.estimate(image, images.CAMERA, DETECTIONS)
                rpc.estimate(image, images.CAMERA, [*DETECTIONS, {"obj_id": 99, "bbox": [10, 10, 20, 20]}])
        bad = httpx.post(deploy_server.http_url + "/v1/poses", content=b"{not json",
                         headers={"content-type": "application/json"}, timeout=10)
        assert bad.status_code == 400
        expr = 'sum(pvit6d_request_duration_seconds_count{outcome="ok"})'
        wait_for(base, expr, lambda r: r and float(r[0]["value"][1]) >= ok_before + 2 * N_EACH)
        # a new series (the first rejection of a reason) needs two samples before rate() sees it
        wait_for(base, "count_over_time(pvit6d_requests_rejected_total[15s])",
                 lambda r: r and float(r[0]["value"][1]) >= 2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def test_prometheus_stores_the_request_duration_histogram(prometheus, deploy_server):
    series = query(prometheus, "pvit6d_request_duration_seconds_bucket")
    assert series, "no pvit6d_request_duration_seconds_bucket series"
    target = deploy_server.http_url.removeprefix("http://")
    assert {s["metric"]["job"] for s in series} == {"pvit6d"}
    assert {s["metric"]["instance"] for s in series} == {target}
    ok = [s for s in series if s["metric"]["outcome"] == "ok"]
    assert {s["metric"]["transport"] for s in ok} == {"rest", "grpc"}
    for transport in ("rest", "grpc"):
        buckets = {s["metric"]["le"]: float(s["value"][1]) for s in ok if s["metric"]["transport"] == transport}
        assert "+Inf" in buckets and buckets["+Inf"] >= N_EACH, buckets
        ordered = [buckets[k] for k in sorted(buckets, key=lambda le: float(le))]
        assert ordered == sorted(ordered), "cumulative buckets"


def test_prometheus_loads_the_alerting_rules(prometheus):
    groups = httpx.get(prometheus + "/api/v1/rules", timeout=10).json()["data"]["groups"]
    rules = {r["name"]: r for g in groups for r in g["rules"]}
    assert {"PoseRejectionAboveCalibration", "PoseConfidenceMedianFalling"} <= set(rules)
    deadline = time.monotonic() + 15
    while any(r["health"] != "ok" for r in rules.values()):  # "unknown" until first evaluated
        assert time.monotonic() < deadline, {k: (r["health"], r.get("lastError")) for k, r in rules.items()}
        time.sleep(0.5)
        groups = httpx.get(prometheus + "/api/v1/rules", timeout=10).json()["data"]["groups"]
        rules = {r["name"]: r for g in groups for r in g["rules"]}
    assert all(r["state"] == "inactive" for r in rules.values())  # no drift on a fresh server


def test_every_dashboard_query_evaluates_in_prometheus(prometheus):
    empty = []
    for title, expr in dashboard.queries(dashboard.load()):
        result = query(prometheus, dashboard.substitute(expr))  # fails on a PromQL error
        values = [float(s["value"][1]) for s in result]
        if not any(v == v for v in values):  # nothing, or only NaN
            empty.append(title)
    for words in PANELS_WITH_DATA:
        hit = [t for t, _ in dashboard.queries(dashboard.load()) if words in t.lower()]
        assert hit, f"no panel titled with {words!r}"
        assert not all(t in empty for t in hit), f"panel {hit[0]!r} shows no data after traffic"
