"""deploy/grafana/ (issue 6, point 2): the dashboard JSON parses, has the panels the issue asks for,
and every query names only metrics that a live server exports; the provisioning files point at the
dashboard folder and the compose Prometheus. (test_prometheus.py also runs every query through a
real Prometheus.)"""

from __future__ import annotations

import re

import httpx
import pytest
import yaml

from tests.deploy import dashboard, promql
from tests.deploy.conftest import DEPLOY

PROVISIONING = DEPLOY / "grafana" / "provisioning"


@pytest.fixture(scope="module")
def exported(deploy_server) -> set[str]:
    return promql.exported_names(httpx.get(deploy_server.http_url + "/metrics", timeout=10).text)


@pytest.fixture(scope="module")
def dash() -> dict:
    return dashboard.load()


def panel(dash: dict, words: str) -> dict:
    found = [p for p in dashboard.panels(dash) if words.lower() in p["title"].lower()]
    assert len(found) == 1, f"expected one panel titled with {words!r}, got {[p['title'] for p in found]}"
    return found[0]


def test_every_query_names_only_exported_metrics(dash, exported):
    queries = dashboard.queries(dash)
    assert len(queries) >= 15
    used = set()
    for title, expr in queries:
        names = promql.metric_names(expr)
        assert names, f"{title}: no metric in {expr!r}"
        unknown = names - exported
        assert not unknown, f"panel {title!r} queries {sorted(unknown)}, which the service does not export"
        used |= names
    for var in dash["templating"]["list"]:
        if var["type"] == "query":
            m = re.fullmatch(r"label_values\((\w+), *(\w+)\)", var["definition"])
            assert m and m.group(1) in exported, var["definition"]
    # the live scrape is the ground truth, not a list in this test
    assert "pvit6d_request_duration_seconds_bucket" in exported and used <= exported


def test_the_metric_name_reader_finds_names_and_only_names():
    expr = ('histogram_quantile(0.95, sum by (transport, le) (rate(pvit6d_request_duration_seconds_bucket'
            '{outcome="ok", transport=~"rest|grpc"}[$__rate_interval]))) / on (instance) group_left sum(up)')
    assert promql.metric_names(expr) == {"pvit6d_request_duration_seconds_bucket", "up"}
    assert promql.metric_names("sum(rate(pvit6d_poses_total{outcome=\"below_threshold\"}[5m])) * 1e3") == \
        {"pvit6d_poses_total"}
    assert promql.metric_names("rate(pvit6d_pose_confidence_bucket[1d] offset 1h) - 0.1") == \
        {"pvit6d_pose_confidence_bucket"}


def test_the_issue_panels_are_there(dash):
    rate = panel(dash, "request rate by transport")
    assert "by (transport" in rate["targets"][0]["expr"] and "pvit6d_request_duration_seconds_count" in \
        rate["targets"][0]["expr"]
    latency = panel(dash, "latency p50 / p95 / p99")
    quantiles = sorted(t["expr"].split("(")[1].split(",")[0] for t in latency["targets"])
    assert quantiles == ["0.5", "0.95", "0.99"]
    for t in latency["targets"]:
        assert "by (transport, le)" in t["expr"] and "pvit6d_request_duration_seconds_bucket" in t["expr"]
    assert "pvit6d_engine_rois_total" in panel(dash, "rois per second")["targets"][0]["expr"]
    assert any("pvit6d_batch_size_rois" in t["expr"] for t in panel(dash, "batch size")["targets"])
    assert any("pvit6d_queue_rois" in t["expr"] for t in panel(dash, "queue depth")["targets"])
    rejected = panel(dash, "rejected requests by reason")["targets"][0]["expr"]
    assert "by (reason)" in rejected and "pvit6d_requests_rejected_total" in rejected

    heat = panel(dash, "pose confidence distribution")
    assert heat["type"] == "heatmap" and heat["repeat"] == "obj_id"
    [target] = heat["targets"]
    assert target["format"] == "heatmap" and "sum by (le)" in target["expr"]
    assert "pvit6d_pose_confidence_bucket" in target["expr"] and "$obj_id" in target["expr"]
    assert heat["options"]["calculate"] is False  # the service's buckets, not Grafana's
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert "pvit6d_pose_confidence_bucket" in variables["obj_id"]["definition"]


def test_the_drift_panels_show_what_the_alerts_compare(dash):
    """Each confidence-drift alert (deploy/prometheus/rules/) has a panel plotting both sides of its comparison."""
    rules = {r["alert"]: r["expr"] for g in yaml.safe_load((DEPLOY / "prometheus" / "rules" /
                                                          "confidence-drift.yml").read_text())["groups"]
             for r in g["rules"]}
    for words, alert in (("rejected share vs calibration", "PoseRejectionAboveCalibration"),
                         ("median pose confidence", "PoseConfidenceMedianFalling")):
        p = panel(dash, words)
        assert p["type"] == "timeseries" and len(p["targets"]) == 2, p["title"]
        shown = set().union(*(promql.metric_names(t["expr"]) for t in p["targets"]))
        assert shown == promql.metric_names(rules[alert]) - {"pvit6d_pose_confidence_count"}, p["title"]
        assert all('obj_id=~"$obj_id"' in t["expr"] for t in p["targets"]), p["title"]
        assert alert in p["description"]
    median = panel(dash, "median pose confidence")["targets"]
    assert "[1h]" in median[0]["expr"] and "[1d] offset 1h" in median[1]["expr"]


def test_panels_use_the_datasource_variable_and_do_not_overlap(dash):
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert variables["datasource"]["query"] == "prometheus"
    cells = set()
    for p in dash["panels"]:
        if p["type"] != "row":
            assert p["datasource"]["uid"] == "${datasource}", p["title"]
            for t in p["targets"]:
                assert t["datasource"]["uid"] == "${datasource}", p["title"]
        g = p["gridPos"]
        assert g["x"] + g["w"] <= 24, p["title"]
        for x in range(g["x"], g["x"] + g["w"]):
            for y in range(g["y"], g["y"] + g["h"]):
                assert (x, y) not in cells, f"{p['title']} overlaps another panel"
                cells.add((x, y))
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids)) and dash["uid"]


def test_provisioning_loads_the_dashboard_from_the_compose_prometheus():
    datasources = yaml.safe_load((PROVISIONING / "datasources" / "prometheus.yml").read_text())
    [ds] = datasources["datasources"]
    assert ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090" and ds["isDefault"] is True
    providers = yaml.safe_load((PROVISIONING / "dashboards" / "pvit6d.yml").read_text())
    [provider] = providers["providers"]
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    mounts = dict(v.split(":")[:2] for v in compose["services"]["grafana"]["volumes"] if v.startswith("./"))
    assert mounts["./grafana/dashboards"] == provider["options"]["path"]
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    assert compose["services"]["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"] == \
        provider["options"]["path"] + "/" + dashboard.DASHBOARD.name
    assert "prometheus" in compose["services"]
