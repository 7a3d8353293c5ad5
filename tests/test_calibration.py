"""Per-object calibrated thresholds: the exact thresholds of constructed sets, the bound's refusal of thin
support, the JSON round trip, and the checksummed file a checkpoint carries."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from pvit6d.calibration import (
    Calibration,
    CalibrationError,
    CalibrationSet,
    calibrate,
    calibrate_object,
    check_calibration,
    wilson_lower_bound,
)


def test_wilson_lower_bound_matches_the_closed_form():
    # p = 8/10, z = 1.6449 (one-sided 95 %): (p + z^2/2n - z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)
    z = 1.6448536269514722
    p, n = 0.8, 10
    expected = (p + z * z / (2 * n) - z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (1 + z * z / n)
    assert wilson_lower_bound(8, 10) == pytest.approx(expected, rel=1e-12)
    assert wilson_lower_bound(0, 0) == 0.0
    assert wilson_lower_bound(10, 10) < 1.0
    assert wilson_lower_bound(90, 100, 0.99) < wilson_lower_bound(90, 100, 0.95) < 0.9
    with pytest.raises(CalibrationError):
        wilson_lower_bound(11, 10)


def test_the_threshold_is_the_lowest_whose_bound_reaches_the_precision():
    # 40 correct poses at confidences 0.99 .. 0.60, then wrong ones at 0.59, 0.58, 0.57, then 10 correct below.
    conf = [round(0.99 - 0.01 * i, 2) for i in range(40)] + [0.59, 0.58, 0.57] + [0.5 - 0.01 * i for i in range(10)]
    ok = [True] * 40 + [False] * 3 + [True] * 10
    result = calibrate_object(conf, ok, targets=60, precision=0.9)
    # Accepting down to 0.60: 40/40, bound 0.936. Down to 0.59: 40/41, bound 0.892 < 0.9, and lower thresholds
    # add 10 correct poses after 3 wrong ones: at 0.41 (all 53), 50/53, bound 0.860. So the threshold is 0.60.
    assert result.threshold == 0.60
    assert (result.accepted, result.correct, result.targets, result.poses) == (40, 40, 60, 53)
    assert result.precision == 1.0 and result.precision_lower == pytest.approx(wilson_lower_bound(40, 40))
    assert result.recall == pytest.approx(40 / 60)
    # A lower precision accepts everything: 50/53 has a bound of 0.860 >= 0.75.
    loose = calibrate_object(conf, ok, targets=60, precision=0.75)
    assert loose.threshold == pytest.approx(0.41) and loose.accepted == 53 and loose.correct == 50


def test_a_threshold_supported_by_too_few_poses_is_refused():
    # 24 poses, all correct: the bound is 0.899 < 0.9: no threshold. 25: 0.902, accepted.
    few = calibrate_object([0.9] * 24, [True] * 24, targets=24, precision=0.9)
    assert few.threshold is None and few.accepted == 0 and few.recall == 0.0 and few.poses == 24
    enough = calibrate_object([0.9] * 25, [True] * 25, targets=25, precision=0.9)
    assert enough.threshold == 0.9 and enough.accepted == 25
    assert calibrate_object([], [], targets=5, precision=0.9).threshold is None


def test_equal_confidences_are_accepted_together():
    # At 0.8 the two poses of equal confidence come in together (one wrong): 30/31 at 0.8, never 30/30.
    conf = [0.9] * 30 + [0.8, 0.8]
    ok = [True] * 30 + [True, False]
    result = calibrate_object(conf, ok, targets=32, precision=0.85)
    assert result.threshold == 0.8 and (result.accepted, result.correct) == (32, 31)


def test_calibrate_covers_every_object_of_the_targets():
    poses = [(1, 0.9, True)] * 30 + [(2, 0.9, False)] * 30
    cal = calibrate(poses, {1: 30, 2: 30, 3: 4}, 0.9, dataset={"name": "x", "sha256": "0" * 64}, date="2026-12-19")
    assert cal.objects[1].threshold == 0.9
    assert cal.objects[2].threshold is None and cal.objects[3].threshold is None and cal.objects[3].poses == 0
    assert cal.threshold(7) is None
    with pytest.raises(CalibrationError, match=r"in \(0, 1\)"):
        calibrate(poses, {1: 30}, 1.0)


def test_a_calibration_set_round_trips_and_picks_its_precisions():
    poses = [(1, 0.5 + 0.01 * i, True) for i in range(40)]
    a, b = calibrate(poses, {1: 40}, 0.9), calibrate(poses, {1: 40}, 0.75)
    cals = CalibrationSet((b, a))
    again = CalibrationSet.from_json(json.loads(json.dumps(cals.to_json())))
    assert again == cals and again.precisions == (0.9, 0.75) and again.default_precision == 0.9
    assert again.get().precision == 0.9 and again.get(0.75).precision == 0.75
    with pytest.raises(CalibrationError, match=r"no calibration for precision 0\.8"):
        again.get(0.8)
    replaced = again.with_calibration(calibrate(poses[:30], {1: 40}, 0.75))
    assert replaced.get(0.75).objects[1].poses == 30 and replaced.precisions == (0.9, 0.75)
    with pytest.raises(CalibrationError, match="one calibration per precision"):
        CalibrationSet((a, a))
    with pytest.raises(CalibrationError):
        CalibrationSet.from_json({"format": "pvit6d.calibration", "calibrations": [{"precision": 0.9}]})
    with pytest.raises(CalibrationError):
        Calibration.from_json({**a.to_json(), "precision": 2.0})


def test_a_checkpoint_carries_its_calibration_under_a_checksum(tiny_checkpoint: Path):
    from pvit6d.models.checkpoint import CheckpointError, load_checkpoint, save_calibration

    assert load_checkpoint(tiny_checkpoint).calibration is None  # without one: unchanged
    cals = CalibrationSet((calibrate([(1, 0.7, True)] * 30, {1: 30}, 0.9),))
    save_calibration(tiny_checkpoint, cals)
    assert load_checkpoint(tiny_checkpoint).calibration == cals
    path = tiny_checkpoint / "calibration.json"
    path.write_text(path.read_text().replace('"threshold": 0.7', '"threshold": 0.1'))  # tampered
    with pytest.raises(CheckpointError, match=r"checksum mismatch for .*calibration\.json"):
        load_checkpoint(tiny_checkpoint)
    path.unlink()
    with pytest.raises(CheckpointError, match="calibration not found"):
        load_checkpoint(tiny_checkpoint)


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    from pvit6d.models.checkpoint import save_checkpoint
    from pvit6d.models.pvit6d import create_model

    model = create_model("xxs", num_objects=1, input_size=64, scca="none")
    objects = [{"id": 1, "name": "one", "diameter": 100.0, "extent": [50.0, 50.0, 50.0],
                "box_min": [-25.0, -25.0, -25.0], "symmetries_discrete": [], "symmetries_continuous": []}]
    return save_checkpoint(tmp_path / "ckpt", model, objects)


def test_a_check_applies_stored_thresholds_to_other_poses():
    cal = calibrate([(1, 0.9, True)] * 30 + [(1, 0.3, False)] * 5 + [(2, 0.9, False)] * 5, {1: 40, 2: 5, 3: 1}, 0.9)
    assert cal.objects[1].threshold == 0.9 and cal.objects[2].threshold is None
    other = [(1, 0.95, True), (1, 0.92, False), (1, 0.5, True), (2, 0.99, True), (4, 0.99, True)]
    checks = check_calibration(cal, other, {1: 4, 2: 1, 4: 1})
    assert (checks[1].accepted, checks[1].correct, checks[1].poses) == (2, 1, 3)
    assert checks[1].precision == 0.5 and checks[1].recall == 0.25 and checks[1].promised == 0.9
    assert checks[1].calibrated_precision == 1.0
    assert checks[2].accepted == 0 and checks[2].precision is None and checks[2].recall == 0.0  # no threshold
    assert checks[4].threshold is None and checks[4].accepted == 0  # not in the calibration at all
