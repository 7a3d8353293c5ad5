"""Service settings: PVIT6D_* environment, overrides, and clear errors naming each bad variable."""

from __future__ import annotations

import re

import pytest

import service.settings as settings_module
from service.settings import ServiceSettings, SettingsError, load_settings, unknown_environment_settings


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    import os

    for key in list(os.environ):
        if key.startswith("PVIT6D_"):
            monkeypatch.delenv(key)


def test_defaults_are_the_documented_ones():
    s = load_settings()
    assert (s.http_port, s.grpc_port, s.device, s.precision) == (8000, 50051, "auto", "auto")
    assert s.max_body_bytes == 16 * 1024 * 1024 and s.grpc_max_message_bytes == 16 * 1024 * 1024
    assert s.checkpoint is None and s.api_token is None and not s.tls


def test_environment_is_read_and_overrides_win(monkeypatch, tmp_path):
    (tmp_path / "model.json").write_text("{}")
    monkeypatch.setenv("PVIT6D_HTTP_PORT", "9001")
    monkeypatch.setenv("PVIT6D_GRPC_PORT", "9002")
    monkeypatch.setenv("PVIT6D_MAX_BATCH_ROIS", "8")
    monkeypatch.setenv("PVIT6D_MAX_WAIT_MS", "2.5")
    monkeypatch.setenv("PVIT6D_MIN_CONFIDENCE", "0.3")
    monkeypatch.setenv("PVIT6D_CHECKPOINT", str(tmp_path))
    monkeypatch.setenv("PVIT6D_WARMUP_BATCH_SIZES", "1,4,16")
    monkeypatch.setenv("PVIT6D_API_TOKEN", "a-long-enough-token")
    s = load_settings(grpc_port=9100, max_wait_ms=None)
    assert (s.http_port, s.grpc_port, s.max_batch_rois, s.max_wait_ms, s.min_confidence) == (9001, 9100, 8, 2.5, 0.3)
    assert s.checkpoint == tmp_path and s.warmup_batch_sizes == (1, 4, 16)
    assert s.api_token is not None and s.api_token.get_secret_value() == "a-long-enough-token"
    assert "a-long-enough-token" not in repr(s)


def test_every_bad_variable_is_named_in_one_error(monkeypatch):
    monkeypatch.setenv("PVIT6D_MAX_WAIT_MS", "soon")
    monkeypatch.setenv("PVIT6D_PRECISION", "fp16")
    monkeypatch.setenv("PVIT6D_DEVICE", "tpu")
    monkeypatch.setenv("PVIT6D_HTTP_PORT", "70000")
    with pytest.raises(SettingsError) as info:
        load_settings()
    text = str(info.value)
    for name in ("PVIT6D_MAX_WAIT_MS", "PVIT6D_PRECISION", "PVIT6D_DEVICE", "PVIT6D_HTTP_PORT"):
        assert name in text
    assert "'soon'" in text and "'tpu'" in text


@pytest.mark.parametrize(("overrides", "expected"), [
    ({"tls_cert": "/nonexistent/cert.pem"}, "PVIT6D_TLS_CERT: file not found"),
    ({"checkpoint": "/nonexistent/ckpt"}, "PVIT6D_CHECKPOINT: no checkpoint at /nonexistent/ckpt"),
    ({"http_port": 7000, "grpc_port": 7000}, "both 7000"),
    ({"max_detections": 300, "max_queue_rois": 100}, "could never be admitted"),
    ({"max_detections": 30, "views": 9, "max_queue_rois": 256}, "is 270 crops, over PVIT6D_MAX_QUEUE_ROIS"),
    ({"max_batch_rois": 0}, "PVIT6D_MAX_BATCH_ROIS"),
    ({"min_confidence": 1.5}, "PVIT6D_MIN_CONFIDENCE"),
    ({"warmup_batch_sizes": "1,0"}, "PVIT6D_WARMUP_BATCH_SIZES"),
    ({"unknown_thing": 1}, "PVIT6D_UNKNOWN_THING"),
])
def test_inconsistent_settings_are_refused(overrides, expected):
    with pytest.raises(SettingsError, match=expected):
        load_settings(**overrides)


def test_tls_files_must_come_together(tmp_path):
    cert = tmp_path / "c.pem"
    cert.write_text("x")
    with pytest.raises(SettingsError, match="PVIT6D_TLS_CERT and PVIT6D_TLS_KEY must be set together"):
        load_settings(tls_cert=cert)
    with pytest.raises(SettingsError, match="PVIT6D_TLS_CLIENT_CA"):
        load_settings(tls_client_ca=cert)
    assert load_settings(tls_cert=cert, tls_key=cert, tls_client_ca=cert).tls


def test_a_short_token_is_refused_without_echoing_it():
    with pytest.raises(SettingsError) as info:
        load_settings(api_token="short-secret")
    assert "PVIT6D_API_TOKEN" in str(info.value) and "short-secret" not in str(info.value)
    assert load_settings(api_token="").api_token is None


def test_unknown_variables_are_reported_and_nothing_is_built_at_import():
    env = {"PVIT6D_HTTP_PORT": "1", "PVIT6D_MAX_BATCH_ROI": "3", "PVIT6D_LMO_DIR": "/x", "OTHER": "1"}
    assert unknown_environment_settings(env) == ["PVIT6D_MAX_BATCH_ROI"]
    assert not any(isinstance(v, ServiceSettings) for v in vars(settings_module).values())


def test_box_fit_is_on_unless_turned_off(monkeypatch):
    """PVIT6D_BOX_FIT reaches the estimator the service loads (the bundled model)."""
    from service.app import estimator_loader

    assert estimator_loader(load_settings())().box_fit is not None
    monkeypatch.setenv("PVIT6D_BOX_FIT", "false")
    settings = load_settings()
    assert settings.box_fit is False and estimator_loader(settings)().box_fit is None


def test_views_reach_the_estimator_and_bad_counts_are_refused(monkeypatch):
    """PVIT6D_VIEWS (default 1) reaches the estimator the service loads; a count it cannot crop is an error
    that names the variable."""
    from service.app import estimator_loader

    assert load_settings().views == 1
    monkeypatch.setenv("PVIT6D_VIEWS", "5")
    with pytest.raises(SettingsError, match="raise PVIT6D_MAX_QUEUE_ROIS to 500 or lower PVIT6D_MAX_DETECTIONS to 51"):
        load_settings()  # 100 detections at 5 views are 500 crops, over the default queue of 256
    monkeypatch.setenv("PVIT6D_MAX_QUEUE_ROIS", "500")
    assert estimator_loader(load_settings())().views.count == 5
    monkeypatch.setenv("PVIT6D_VIEWS", "4")
    with pytest.raises(SettingsError, match="PVIT6D_VIEWS: must be one of 1, 3, 5, 9"):
        load_settings()


@pytest.mark.parametrize(("env", "expected"), [
    ({}, ("auto", None)),
    ({"PVIT6D_MIN_CONFIDENCE": "calibrated"}, ("calibrated", None)),
    ({"PVIT6D_MIN_CONFIDENCE": "Calibrated", "PVIT6D_MIN_PRECISION": "0.75"}, ("calibrated", 0.75)),
    ({"PVIT6D_MIN_PRECISION": "0.9"}, ("auto", 0.9)),
    ({"PVIT6D_MIN_CONFIDENCE": "0.3"}, (0.3, None)),
    ({"PVIT6D_MIN_CONFIDENCE": "1"}, (1.0, None)),
])
def test_min_confidence_is_a_number_calibrated_or_auto(monkeypatch, env, expected):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    s = load_settings()
    assert (s.min_confidence, s.min_precision) == expected


@pytest.mark.parametrize(("env", "expected"), [
    ({"PVIT6D_MIN_CONFIDENCE": "strict"}, "PVIT6D_MIN_CONFIDENCE: expected a number in [0, 1], 'calibrated' or "
                                          "'auto' (got 'strict')"),
    ({"PVIT6D_MIN_CONFIDENCE": "nan"}, "PVIT6D_MIN_CONFIDENCE: expected a number in [0, 1]"),
    ({"PVIT6D_MIN_CONFIDENCE": "-0.1"}, "PVIT6D_MIN_CONFIDENCE: expected a number in [0, 1]"),
    ({"PVIT6D_MIN_PRECISION": "1"}, "PVIT6D_MIN_PRECISION: Input should be less than 1"),
    ({"PVIT6D_MIN_PRECISION": "0"}, "PVIT6D_MIN_PRECISION: Input should be greater than 0"),
    ({"PVIT6D_MIN_CONFIDENCE": "0.2", "PVIT6D_MIN_PRECISION": "0.9"},
     "PVIT6D_MIN_PRECISION (0.9) picks calibrated thresholds, but PVIT6D_MIN_CONFIDENCE (0.2) sets a global"),
])
def test_bad_threshold_settings_are_named(monkeypatch, env, expected):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with pytest.raises(SettingsError, match=re.escape(expected)):
        load_settings()
