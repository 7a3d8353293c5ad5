"""deploy/k8s/ (issue 6, point 3): every manifest parses and validates offline (core kinds against
the Kubernetes OpenAPI schemas bundled by kubernetes-validate, strict; the ServiceMonitor CRD
against tests/deploy/schemas/servicemonitor.schema.json), and the Deployment has the restricted
security context, the right probes, a grace period above the drain, requests and limits; the
Services, HPA (Prometheus adapter custom metric), PDB, ServiceMonitor and ConfigMap fit together
and fit the service (its settings, ports and metrics) and the image (its user)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import jsonschema
import kubernetes_validate
import pytest
import yaml

from service.metrics import ServiceMetrics
from service.settings import ServiceSettings, load_settings, unknown_environment_settings
from tests.deploy import dockerfile, promql
from tests.deploy.conftest import DEPLOY, REPO

K8S = DEPLOY / "k8s"
KUBERNETES_VERSIONS = ("1.29.0", kubernetes_validate.latest_version())
CRD_SCHEMAS = {("monitoring.coreos.com/v1", "ServiceMonitor"): Path(__file__).parent / "schemas" /
               "servicemonitor.schema.json",
               ("monitoring.coreos.com/v1", "PrometheusRule"): Path(__file__).parent / "schemas" /
               "prometheusrule.schema.json"}
ALERT_RULES = DEPLOY / "prometheus" / "rules" / "confidence-drift.yml"
NOT_KUBERNETES_OBJECTS = {"kustomization.yaml", "prometheus-adapter/values.yaml"}


def manifest_files() -> list[Path]:
    files = sorted(K8S.rglob("*.yaml"))
    return [f for f in files if f.relative_to(K8S).as_posix() not in NOT_KUBERNETES_OBJECTS]


def documents() -> list[tuple[Path, dict[str, Any]]]:
    out = []
    for f in manifest_files():
        for doc in yaml.safe_load_all(f.read_text()):
            if doc is not None:
                out.append((f, doc))
    return out


def by_kind() -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for _, doc in documents():
        assert doc["kind"] not in out or doc["kind"] == "Service", doc["kind"]
        out.setdefault(doc["kind"], doc)
    return out


def services() -> dict[str, dict[str, Any]]:
    return {d["metadata"]["name"]: d for _, d in documents() if d["kind"] == "Service"}


@pytest.fixture(scope="module")
def deployment() -> dict[str, Any]:
    return by_kind()["Deployment"]


@pytest.fixture(scope="module")
def pod(deployment) -> dict[str, Any]:
    return deployment["spec"]["template"]["spec"]


@pytest.fixture(scope="module")
def container(pod) -> dict[str, Any]:
    assert len(pod["containers"]) == 1
    return pod["containers"][0]


@pytest.fixture(scope="module")
def settings_map() -> dict[str, str]:
    return by_kind()["ConfigMap"]["data"]


def crd_validator(api_version: str, kind: str) -> jsonschema.Draft202012Validator:
    schema = json.loads(CRD_SCHEMAS[(api_version, kind)].read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


# -- offline validation ------------------------------------------------------------------------------

@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_every_manifest_validates_against_the_kubernetes_schemas(version):
    kinds = set()
    for path, doc in documents():
        key = (doc.get("apiVersion"), doc.get("kind"))
        if key in CRD_SCHEMAS:
            errors = sorted(crd_validator(*key).iter_errors(doc), key=str)
            assert not errors, f"{path.name}: {errors[0].message} at {list(errors[0].absolute_path)}"
        else:
            kubernetes_validate.validate(doc, version, strict=True)  # raises on any problem
        kinds.add(doc["kind"])
    assert kinds == {"Namespace", "ConfigMap", "Deployment", "Service", "HorizontalPodAutoscaler",
                     "PodDisruptionBudget", "ServiceMonitor", "PrometheusRule"}


def test_the_validators_reject_mistakes(deployment):
    bad = json.loads(json.dumps(deployment))
    bad["spec"]["template"]["spec"]["containers"][0]["securityContxt"] = {}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, KUBERNETES_VERSIONS[-1], strict=True)
    monitor = by_kind()["ServiceMonitor"]
    validator = crd_validator(monitor["apiVersion"], monitor["kind"])
    for edit in ({"intervall": "15s"}, {"interval": "15 seconds"}, {"path": "metrics"}):
        broken = json.loads(json.dumps(monitor))
        broken["spec"]["endpoints"][0].update(edit)
        assert list(validator.iter_errors(broken)), f"{edit} passed the ServiceMonitor schema"
    rule = by_kind()["PrometheusRule"]
    validator = crd_validator(rule["apiVersion"], rule["kind"])
    for edit in ({"fore": "15m"}, {"for": "15 minutes"}, {"alert": "has spaces"}):
        broken = json.loads(json.dumps(rule))
        broken["spec"]["groups"][0]["rules"][0].update(edit)
        assert list(validator.iter_errors(broken)), f"{edit} passed the PrometheusRule schema"


def test_kustomization_lists_every_manifest_once():
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    listed = kust["resources"]
    assert len(listed) == len(set(listed))
    top_level = sorted(f.name for f in manifest_files() if f.parent == K8S)
    assert sorted(listed) == top_level
    assert kust["namespace"] == by_kind()["Namespace"]["metadata"]["name"]
    image = by_kind()["Deployment"]["spec"]["template"]["spec"]["containers"][0]["image"]
    assert [i["name"] for i in kust["images"]] == [image.split(":")[0]]


# -- the pod: security, probes, grace, resources ------------------------------------------------------

def test_restricted_security_context(pod, container):
    image_user = dockerfile.stages(REPO / "Dockerfile")[1][-1].all("USER")[-1].args
    uid, _, gid = image_user.partition(":")
    psc, csc = pod["securityContext"], container["securityContext"]
    for sc in (psc, csc):
        assert sc["runAsNonRoot"] is True
        assert sc["runAsUser"] == int(uid) and sc["runAsGroup"] == int(gid)
        assert sc["seccompProfile"] == {"type": "RuntimeDefault"}
    assert csc["readOnlyRootFilesystem"] is True
    assert csc["allowPrivilegeEscalation"] is False
    assert csc["privileged"] is False
    assert csc["capabilities"] == {"drop": ["ALL"]}
    for key in ("hostNetwork", "hostPID", "hostIPC"):
        assert not pod.get(key, False)
    assert pod["automountServiceAccountToken"] is False
    # Service links off: they would inject PVIT6D_HTTP_PORT=tcp://... for the Service pvit6d-http.
    assert pod["enableServiceLinks"] is False
    assert all("hostPath" not in v for v in pod["volumes"])
    ns = by_kind()["Namespace"]["metadata"]["labels"]
    assert ns["pod-security.kubernetes.io/enforce"] == "restricted"


def test_tmp_is_a_writable_emptydir(pod, container):
    mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
    assert "/tmp" in mounts, "the gRPC contract is compiled into $TMPDIR=/tmp at start"
    volume = next(v for v in pod["volumes"] if v["name"] == mounts["/tmp"])
    assert "emptyDir" in volume
    env = {k: v for i in dockerfile.stages(REPO / "Dockerfile")[1][-1].all("ENV") for k, v in i.key_values().items()}
    assert env["TMPDIR"] == "/tmp" and env["HOME"] == "/tmp"


def test_probes_use_the_right_health_endpoints(container):
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert ports == {"http": 8000, "grpc": 50051}
    expected = {"startupProbe": "/healthz/ready", "readinessProbe": "/healthz/ready", "livenessProbe": "/healthz/live"}
    for probe, path in expected.items():
        get = container[probe]["httpGet"]
        assert get["path"] == path, probe
        assert ports.get(get["port"], get["port"]) == 8000, probe
    startup = container["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 180, "model load + warm-up need minutes"
    live = container["livenessProbe"]
    assert live["periodSeconds"] * live["failureThreshold"] >= 20  # no restart on one slow answer


def test_grace_period_covers_prestop_and_drain(pod, container, settings_map):
    drain = float(settings_map["PVIT6D_DRAIN_TIMEOUT_S"])
    command = container["lifecycle"]["preStop"]["exec"]["command"]
    assert command[0] == "sleep"
    pre_stop = float(command[1])
    assert 0 < pre_stop <= 15
    grace = pod["terminationGracePeriodSeconds"]
    assert grace > pre_stop + drain, f"SIGKILL at {grace} s would cut the {drain} s drain after {pre_stop} s"
    assert drain == ServiceSettings.model_fields["drain_timeout_s"].default


def test_requests_limits_and_the_gpu(container):
    res = container["resources"]
    for key in ("cpu", "memory"):
        assert key in res["requests"] and key in res["limits"], key
    assert res["limits"]["nvidia.com/gpu"] == "1"
    assert res["requests"].get("nvidia.com/gpu", res["limits"]["nvidia.com/gpu"]) == res["limits"]["nvidia.com/gpu"]

    def cpu(v: str) -> float:
        return float(v[:-1]) / 1000 if v.endswith("m") else float(v)

    def mem(v: str) -> float:
        units = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30}
        return float(v[:-2]) * units[v[-2:]] if v[-2:] in units else float(v)

    assert cpu(res["requests"]["cpu"]) <= cpu(res["limits"]["cpu"])
    assert mem(res["requests"]["memory"]) <= mem(res["limits"]["memory"])


def test_rollout_never_drops_below_the_ready_pods(deployment):
    rolling = deployment["spec"]["strategy"]["rollingUpdate"]
    assert deployment["spec"]["strategy"]["type"] == "RollingUpdate"
    assert rolling == {"maxUnavailable": 0, "maxSurge": 1}
    assert "replicas" not in deployment["spec"], "the HPA owns the replica count"


# -- settings -------------------------------------------------------------------------------------------

def test_the_configmap_holds_valid_settings_and_no_secret(settings_map, container, monkeypatch):
    assert unknown_environment_settings(settings_map) == []
    for name in list(os.environ):
        if name.startswith("PVIT6D_"):
            monkeypatch.delenv(name)
    for name, value in settings_map.items():
        monkeypatch.setenv(name, value)
    settings = load_settings()  # raises SettingsError on any invalid value
    assert settings.http_port == 8000 and settings.grpc_port == 50051
    assert settings.torch_threads == int(float(container["resources"]["limits"]["cpu"]))
    for name in settings_map:
        assert not re.search(r"TOKEN|KEY|PASSWORD|SECRET", name), f"{name} belongs in a Secret"
    assert container["envFrom"] == [{"configMapRef": {"name": by_kind()["ConfigMap"]["metadata"]["name"]}}]
    token = next(e for e in container["env"] if e["name"] == "PVIT6D_API_TOKEN")
    assert token["valueFrom"]["secretKeyRef"]["optional"] is True


# -- Services, HPA, PDB, ServiceMonitor ------------------------------------------------------------------

def test_services_route_http_and_grpc_to_the_pods(deployment):
    pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
    svc = services()
    http, grpc = svc["pvit6d-http"]["spec"], svc["pvit6d-grpc"]["spec"]
    for spec in (http, grpc):
        assert spec["selector"].items() <= pod_labels.items()
    assert [(p["port"], p["targetPort"]) for p in http["ports"]] == [(8000, "http")]
    assert [(p["port"], p["targetPort"], p["appProtocol"]) for p in grpc["ports"]] == [(50051, "grpc", "grpc")]
    assert grpc["clusterIP"] == "None", "headless: clients balance gRPC calls over the pod addresses"
    assert grpc.get("publishNotReadyAddresses", False) is False


def test_hpa_scales_on_the_queue_metric_through_the_adapter(deployment, settings_map):
    hpa = by_kind()["HorizontalPodAutoscaler"]["spec"]
    assert hpa["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment",
                                     "name": deployment["metadata"]["name"]}
    assert hpa["minReplicas"] >= 2 and hpa["maxReplicas"] > hpa["minReplicas"]
    [metric] = hpa["metrics"]
    assert metric["type"] == "Pods"
    name = metric["pods"]["metric"]["name"]
    exported = promql.exported_names(ServiceMetrics().render().decode())
    assert name == "pvit6d_queue_rois" and name in exported
    target = float(metric["pods"]["target"]["averageValue"])
    assert metric["pods"]["target"]["type"] == "AverageValue"
    assert 1 <= target < int(settings_map["PVIT6D_MAX_QUEUE_ROIS"])
    assert target <= int(settings_map["PVIT6D_MAX_BATCH_ROIS"]), "saturation shows before a full batch waits"

    adapter = yaml.safe_load((K8S / "prometheus-adapter" / "values.yaml").read_text())
    [rule] = adapter["rules"]["custom"]
    assert rule["name"]["as"] == name
    assert promql.metric_names(rule["seriesQuery"]) == {name}
    assert re.search(rule["name"]["matches"], name)
    assert rule["resources"]["overrides"] == {"namespace": {"resource": "namespace"}, "pod": {"resource": "pod"}}
    for placeholder in ("<<.Series>>", "<<.LabelMatchers>>", "<<.GroupBy>>"):
        assert placeholder in rule["metricsQuery"]


def test_pdb_keeps_one_pod_serving(deployment):
    pdb = by_kind()["PodDisruptionBudget"]["spec"]
    hpa = by_kind()["HorizontalPodAutoscaler"]["spec"]
    assert pdb["selector"]["matchLabels"].items() <= deployment["spec"]["template"]["metadata"]["labels"].items()
    if "maxUnavailable" in pdb:
        assert pdb["maxUnavailable"] < hpa["minReplicas"]
    else:
        assert 1 <= pdb["minAvailable"] < hpa["minReplicas"]


def test_the_prometheusrule_holds_the_compose_alerting_rules():
    rule = by_kind()["PrometheusRule"]
    assert rule["spec"] == yaml.safe_load(ALERT_RULES.read_text()), f"copy {ALERT_RULES.name}'s groups into it"
    assert rule["metadata"]["labels"]["release"] == by_kind()["ServiceMonitor"]["metadata"]["labels"]["release"]
    exported = promql.exported_names(ServiceMetrics().render().decode())
    for group in rule["spec"]["groups"]:
        for r in group["rules"]:
            assert promql.metric_names(r["expr"]) <= exported, r["alert"]


def test_servicemonitor_scrapes_the_http_service():
    monitor = by_kind()["ServiceMonitor"]["spec"]
    http = services()["pvit6d-http"]
    assert monitor["selector"]["matchLabels"].items() <= http["metadata"]["labels"].items()
    grpc = services()["pvit6d-grpc"]
    assert not monitor["selector"]["matchLabels"].items() <= grpc["metadata"]["labels"].items()
    [endpoint] = monitor["endpoints"]
    assert endpoint["port"] in {p["name"] for p in http["spec"]["ports"]}
    assert endpoint["path"] == "/metrics"
