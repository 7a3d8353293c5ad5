"""service/thresholds.py: the settings resolved against the model's calibration, and per-request choices."""

from __future__ import annotations

import pytest

from service.errors import ServiceError
from service.thresholds import ThresholdPolicy, ThresholdSettingsError
from tests.service.calibrations import STUB_TABLE, calibration_set

CALIBRATED = calibration_set(STUB_TABLE)


def judged(thresholds, confidences: dict[int, float]) -> dict[int, tuple[str | None, float | None, float | None]]:
    out = {}
    for obj, conf in confidences.items():
        t = thresholds.for_object(obj)
        out[obj] = (t.judge(conf), t.value, t.precision)
    return out


def test_auto_is_zero_without_a_calibration_and_today_behaviour_holds():
    policy = ThresholdPolicy.resolve("auto", None, None)
    assert (policy.default.min_confidence, policy.default.min_precision, policy.precisions) == (0.0, None, ())
    assert judged(policy.default, {1: 0.0, 2: 0.4}) == {1: (None, 0.0, None), 2: (None, 0.0, None)}
    request = policy.for_request(0.5, None)
    assert judged(request, {1: 0.5, 2: 0.49}) == {1: (None, 0.5, None), 2: ("below_threshold", 0.5, None)}


def test_auto_is_calibrated_at_the_highest_precision_when_the_model_has_one():
    policy = ThresholdPolicy.resolve("auto", None, CALIBRATED)
    assert (policy.default.min_confidence, policy.default.min_precision) == (None, 0.9)
    assert judged(policy.default, {1: 0.6, 2: 0.99}) == {1: (None, 0.6, 0.9), 2: ("not_calibrated", None, 0.9)}
    assert judged(policy.default, {1: 0.5999})[1] == ("below_threshold", 0.6, 0.9)


def test_a_request_picks_a_stored_precision_or_a_global_number():
    policy = ThresholdPolicy.resolve("calibrated", 0.75, CALIBRATED)
    assert policy.default.min_precision == 0.75
    assert judged(policy.for_request(None, None), {1: 0.3, 2: 0.45}) == {
        1: (None, 0.3, 0.75), 2: ("below_threshold", 0.5, 0.75)}
    assert judged(policy.for_request(None, 0.5), {1: 0.2, 2: 0.9}) == {
        1: (None, 0.1, 0.5), 2: ("not_calibrated", None, 0.5)}  # object 2 is not in the 0.5 calibration
    assert judged(policy.for_request(0.25, None), {1: 0.2, 2: 0.9}) == {
        1: ("below_threshold", 0.25, None), 2: (None, 0.25, None)}
    assert policy.for_request(None, 0.9 + 1e-12).min_precision == 0.9


def test_a_global_setting_still_lets_requests_ask_for_a_precision():
    policy = ThresholdPolicy.resolve(0.2, None, CALIBRATED)
    assert (policy.default.min_confidence, policy.default.min_precision) == (0.2, None)
    assert policy.for_request(None, 0.75).min_precision == 0.75


@pytest.mark.parametrize(("precision", "calibrations", "words"), [
    (0.8, CALIBRATED, "0.9, 0.75, 0.5"),
    (0.9, None, "carries no calibration"),
])
def test_an_unknown_precision_is_refused_with_its_code(precision, calibrations, words):
    policy = ThresholdPolicy.resolve("auto", None, calibrations)
    with pytest.raises(ServiceError) as info:
        policy.for_request(None, precision)
    assert (info.value.code, info.value.http_status) == ("unknown_precision", 400)
    assert words in info.value.message


@pytest.mark.parametrize(("min_confidence", "min_precision", "calibrations", "words"), [
    ("calibrated", None, None, "PVIT6D_MIN_CONFIDENCE=calibrated asks for calibrated thresholds, but the model "
                               "carries no calibration"),
    ("auto", 0.9, None, "PVIT6D_MIN_PRECISION=0.9 asks for calibrated thresholds, but the model carries no"),
    ("auto", 0.95, CALIBRATED, "PVIT6D_MIN_PRECISION=0.95, but the model carries calibrations for precisions "
                               "0.9, 0.75, 0.5 only"),
    (0.3, 0.9, CALIBRATED, "PVIT6D_MIN_PRECISION=0.9 needs calibrated thresholds"),
])
def test_settings_the_model_cannot_honour_are_refused(min_confidence, min_precision, calibrations, words):
    with pytest.raises(ThresholdSettingsError, match=words):
        ThresholdPolicy.resolve(min_confidence, min_precision, calibrations)
