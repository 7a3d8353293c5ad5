"""`pvit6d evaluate` end to end on the real LM-O slice with the bundled model: what it writes and
prints is self-consistent (the CSV re-scored by eval-results gives the printed metrics), and the
confidence analysis and the error breakdown cover every target."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import pytest

from pvit6d.evaluation.evaluate import main as evaluate_main
from pvit6d.evaluation.scoring import score_results

BREAKDOWN_KEYS = {"n_targets", "n_with_estimate", "median_lateral_d", "median_depth_d", "median_rotation_deg",
                  "recall_with_gt_t", "recall_with_gt_R", "flipped_pct"}


@pytest.fixture(scope="module")
def evaluated(lmo_dir, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("eval")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert evaluate_main([str(lmo_dir), "--out", str(out), "--json", "--device", "cpu"]) == 0
    return json.loads(buf.getvalue()), out


def test_the_printed_metrics_are_those_of_the_written_csv(evaluated, lmo_dir):
    result, out = evaluated
    csv_path = out / f"pvit6d_{lmo_dir.name}-test.csv"
    rescored = score_results(lmo_dir, csv_path).to_json()
    for key in ("n_targets", "mean_add_s_recall", "mean_auc_add_s", "per_object"):
        got = result[key] if key != "per_object" else {
            k: {m: v[m] for m in ("add_s_recall", "auc_add_s")} for k, v in result[key].items()}
        assert got == rescored[key], key
    assert json.loads((out / "metrics.json").read_text())["mean_add_s_recall"] == result["mean_add_s_recall"]
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= result["n_targets"]
    assert all(float(r["time"]) > 0 for r in rows)


def test_confidence_analysis_is_reported_and_plotted(evaluated):
    result, out = evaluated
    assert -1.0 <= result["spearman_rho"] <= 1.0
    for entry in result["per_object"].values():
        assert entry["spearman_rho"] is None or -1.0 <= entry["spearman_rho"] <= 1.0
    for name in ("recall_vs_confidence.png", "confidence_vs_iou.png"):
        assert (out / name).stat().st_size > 1000
    assert result["seconds_per_image"] > 0


def test_the_error_breakdown_covers_every_target(evaluated):
    result, _ = evaluated
    breakdown = result["error_breakdown"]
    assert set(breakdown["per_object"]) == set(result["per_object"])
    assert breakdown["all"]["n_targets"] == result["n_targets"]
    for obj_id, entry in breakdown["per_object"].items():
        assert set(entry) == BREAKDOWN_KEYS
        # boxes from the ground truth: every target gets an estimate
        assert entry["n_with_estimate"] == entry["n_targets"] > 0, obj_id
        assert entry["median_lateral_d"] >= 0 and entry["median_depth_d"] >= 0
        assert 0 <= entry["median_rotation_deg"] <= 180
        assert 0 <= entry["recall_with_gt_t"] <= 100 and 0 <= entry["recall_with_gt_R"] <= 100
        assert 0 <= entry["flipped_pct"] <= 100


def test_no_box_fit_evaluates_the_network_alone(evaluated, lmo_dir):
    """The default run fits each translation to its box (model.box_fit reported); --no-box-fit does not,
    and its scores differ (the box fit moves the translations, tests/geometry/test_box_fit.py)."""
    result, _ = evaluated
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert evaluate_main([str(lmo_dir), "--json", "--device", "cpu", "--no-box-fit"]) == 0
    plain = json.loads(buf.getvalue())
    assert result["model"]["box_fit"]["weight"] > 0 and plain["model"]["box_fit"] is None
    assert plain["n_targets"] == result["n_targets"]
    assert (plain["mean_auc_add_s"], plain["error_breakdown"]["all"]["median_depth_d"]) != (
        result["mean_auc_add_s"], result["error_breakdown"]["all"]["median_depth_d"])


def test_views_reach_the_estimator_and_change_the_poses(evaluated, lmo_dir):
    """--views 3 crops every target three times (model.views reported) and its combined poses differ from
    the one-view run's; --views 2 is refused."""
    result, _ = evaluated
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert evaluate_main([str(lmo_dir), "--json", "--device", "cpu", "--views", "3"]) == 0
    three = json.loads(buf.getvalue())
    assert result["model"]["views"]["count"] == 1 and three["model"]["views"]["count"] == 3
    assert three["n_targets"] == result["n_targets"]
    median_rotation = [r["error_breakdown"]["all"]["median_rotation_deg"] for r in (three, result)]
    assert median_rotation[0] != median_rotation[1]
    with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
        evaluate_main([str(lmo_dir), "--views", "2"])
