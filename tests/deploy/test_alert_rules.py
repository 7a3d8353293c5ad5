"""The confidence-drift alerts of deploy/prometheus/rules/ under `promtool test rules` (issue 23, point 4).

Synthetic series at one sample a minute, built here so that each scenario reads as rates:
- rejection share: object 1 (calibration rejects 25 %) goes from 20 % to 60 % rejected and fires;
  object 2 (calibration rejects 60 %) at 70 % stays within the margin; object 3 is rejected 100 % of
  the time but sees 30 poses an hour, under the 50 the alert needs.
- median confidence: object 1's poses move from 0.6-0.8 (median 0.7) to 0.4-0.6 (median 0.5) after
  25 hours and it fires; object 2 stays at 0.7; object 3 drops as object 1 does on 30 poses an hour.
A deliberately wrong expectation must make promtool fail, so these tests can fail.
"""

from __future__ import annotations

import copy
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.deploy.conftest import DEPLOY
from tests.deploy.test_prometheus import tool

RULES = DEPLOY / "prometheus" / "rules" / "confidence-drift.yml"
CONFIDENCE_BUCKETS = ("0.4", "0.5", "0.6", "0.7", "0.8", "1", "+Inf")  # a subset of the service's 0.05 steps


def counter(*phases: tuple[int, float]) -> str:
    """Expanding notation of a counter from 0 that grows `rate` a minute for `minutes`, phase after phase."""
    parts, value, first = [], 0.0, True
    for minutes, rate in phases:
        if first:
            parts.append(f"0+{rate:g}x{minutes}")
            value = rate * minutes
            first = False
        else:
            parts.append(f"{value + rate:g}+{rate:g}x{minutes - 1}")
            value += rate * minutes
    return " ".join(parts)


def constant(value: float, minutes: int) -> str:
    return f"{value:g}+0x{minutes}"


def calibrated(obj: int, outcome: str, values: str) -> dict[str, str]:
    return {"series": f'pvit6d_calibrated_poses_total{{obj_id="{obj}",precision="0.9",outcome="{outcome}",'
                      f'instance="a:8000",job="pvit6d"}}', "values": values}


def rejection_case() -> dict[str, Any]:
    minutes = 300  # 2 h healthy, then 3 h drifted
    series = [
        calibrated(1, "accepted", counter((120, 8), (180, 4))),
        calibrated(1, "below_threshold", counter((120, 2), (180, 6))),
        calibrated(1, "not_calibrated", constant(0, minutes)),
        calibrated(2, "accepted", counter((minutes, 3))),
        calibrated(2, "below_threshold", counter((minutes, 7))),
        calibrated(3, "accepted", constant(0, minutes)),
        calibrated(3, "below_threshold", counter((minutes, 0.5))),
    ]
    for obj, ratio in ((1, 0.25), (2, 0.6), (3, 0.1)):
        series.append({"series": f'pvit6d_calibration_rejected_ratio{{obj_id="{obj}",precision="0.9",'
                                 f'instance="a:8000",job="pvit6d"}}', "values": constant(ratio, minutes)})
    firing = {"exp_labels": {"severity": "warning", "obj_id": "1", "precision": "0.9"},
              "exp_annotations": {
                  "summary": "Object 1: 60% of its poses rejected in the last hour (calibrated precision 0.9)",
                  "description": "Its calibration rejected far fewer on the calibration set "
                                 "(pvit6d_calibration_rejected_ratio). The scenes, lighting or camera may have moved "
                                 "away from what the model was calibrated on: check the images, recalibrate (pvit6d "
                                 "calibrate) or retrain."}}
    return {"interval": "1m", "input_series": series, "alert_rule_test": [
        {"eval_time": "120m", "alertname": "PoseRejectionAboveCalibration", "exp_alerts": []},
        {"eval_time": "150m", "alertname": "PoseRejectionAboveCalibration", "exp_alerts": []},  # 20-60 % mixed
        {"eval_time": "240m", "alertname": "PoseRejectionAboveCalibration", "exp_alerts": [firing]},
        {"eval_time": "299m", "alertname": "PoseRejectionAboveCalibration", "exp_alerts": [firing]},
    ]}


def confidence_buckets(obj: int, per_minute: dict[str, tuple[float, float]], healthy: int, drifted: int) -> list:
    """per_minute: le -> (cumulative count a minute while healthy, while drifted)."""
    return [{"series": f'pvit6d_pose_confidence_bucket{{obj_id="{obj}",le="{le}",instance="a:8000",job="pvit6d"}}',
             "values": counter((healthy, a), (drifted, b))} for le, (a, b) in per_minute.items()] + [
            {"series": f'pvit6d_pose_confidence_count{{obj_id="{obj}",instance="a:8000",job="pvit6d"}}',
             "values": counter((healthy, per_minute["+Inf"][0]), (drifted, per_minute["+Inf"][1]))}]


def median_case() -> dict[str, Any]:
    healthy, drifted = 25 * 60, 120
    # 10 poses a minute: uniform on 0.6-0.8 (median 0.7), then on 0.4-0.6 (median 0.5)
    falling = dict(zip(CONFIDENCE_BUCKETS, [(0, 0), (0, 5), (0, 10), (5, 10), (10, 10), (10, 10), (10, 10)],
                       strict=True))
    steady = dict(zip(CONFIDENCE_BUCKETS, [(0, 0), (0, 0), (0, 0), (5, 5), (10, 10), (10, 10), (10, 10)], strict=True))
    sparse = {le: (a / 20, b / 20) for le, (a, b) in falling.items()}  # 30 poses an hour
    series = (confidence_buckets(1, falling, healthy, drifted) + confidence_buckets(2, steady, healthy, drifted)
              + confidence_buckets(3, sparse, healthy, drifted))
    firing = {"exp_labels": {"severity": "warning", "obj_id": "1"}, "exp_annotations": {
        "summary": "Object 1: median pose confidence 0.50 in the last hour, more than 0.1 under the day before",
        "description": "The model is less sure of this object than it was (pvit6d_pose_confidence). Fewer of its "
                       "poses pass their thresholds; check the images and the detector."}}
    start = healthy  # minute the drift begins
    return {"interval": "1m", "input_series": series, "alert_rule_test": [
        {"eval_time": f"{start}m", "alertname": "PoseConfidenceMedianFalling", "exp_alerts": []},
        {"eval_time": f"{start + 40}m", "alertname": "PoseConfidenceMedianFalling", "exp_alerts": []},  # pending
        {"eval_time": f"{start + 100}m", "alertname": "PoseConfidenceMedianFalling", "exp_alerts": [firing]},
    ]}


def run_promtool(tmp_path: Path, tests: list[dict[str, Any]]) -> subprocess.CompletedProcess[str]:
    path = tmp_path / "confidence-drift.test.yml"
    path.write_text(yaml.safe_dump({"rule_files": [str(RULES)], "evaluation_interval": "1m", "tests": tests},
                                   sort_keys=False))
    return subprocess.run([tool("promtool"), "test", "rules", str(path)], capture_output=True, text=True,
                          timeout=300)


def test_the_rules_file_is_valid():
    proc = subprocess.run([tool("promtool"), "check", "rules", str(RULES)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    alerts = [r["alert"] for g in yaml.safe_load(RULES.read_text())["groups"] for r in g["rules"]]
    assert alerts == ["PoseRejectionAboveCalibration", "PoseConfidenceMedianFalling"]


def test_the_drift_alerts_fire_on_drift_and_only_then(tmp_path):
    proc = run_promtool(tmp_path, [rejection_case(), median_case()])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SUCCESS" in proc.stdout


@pytest.mark.parametrize("case", ["rejection", "median"])
def test_a_wrong_expectation_fails(tmp_path, case):
    test = rejection_case() if case == "rejection" else median_case()
    wrong = copy.deepcopy(test)
    wrong["alert_rule_test"][0]["exp_alerts"] = copy.deepcopy(test["alert_rule_test"][-1]["exp_alerts"])
    proc = run_promtool(tmp_path, [wrong])
    assert proc.returncode != 0 and "FAILED" in proc.stdout + proc.stderr, proc.stdout
