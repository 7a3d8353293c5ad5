"""`pvit6d predict` against a running server (HTTP and gRPC) and `pvit6d serve` argument handling."""

from __future__ import annotations

import argparse
import json
import os

import cv2
import numpy as np
import pytest

from pvit6d.cli.serve import add_serve_arguments, run_serve
from pvit6d.client.predict import add_predict_arguments, run_predict
from tests.service import images


def predict(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    add_predict_arguments(parser)
    return run_predict(parser.parse_args(argv))


@pytest.fixture
def inputs(tmp_path):
    image = tmp_path / "scene.png"
    image.write_bytes(images.png(images.scene(6)))
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps([{"obj_id": 1, "bbox": [40, 50, 60, 40], "score": 0.8},
                                {"obj_id": 2, "bbox": [150, 100, 50, 55]}]))
    return image, dets


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_predict_prints_the_poses_and_writes_the_overlay(server, inputs, tmp_path, capsys, transport):
    image, dets = inputs
    out = tmp_path / f"overlay-{transport}.png"
    where = ["--url", server.http_url] if transport == "http" else ["--grpc", server.grpc_target]
    rc = predict([str(image), "--camera", "300,300,160,120", "--detections", str(dets), *where, "--render", str(out)])
    assert rc == 0
    answer = json.loads(capsys.readouterr().out)
    assert [p["detection"] for p in answer["poses"]] == [0, 1]
    assert len(answer["poses"][0]["R"]) == 9 and len(answer["poses"][0]["t"]) == 3
    overlay = cv2.imread(str(out))
    assert overlay.shape == (images.HEIGHT, images.WIDTH, 3)
    assert np.any(overlay[:, :, ::-1] != images.scene(6))


def test_predict_reports_bad_arguments_and_service_errors(server, inputs, tmp_path, capsys):
    image, dets = inputs
    assert predict([str(image), "--camera", "300,300,160", "--detections", str(dets), "--url", server.http_url]) == 2
    assert "fx,fy,cx,cy" in capsys.readouterr().err
    assert predict([str(tmp_path / "none.png"), "--camera", "1,1,1,1", "--detections", str(dets)]) == 2
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"GIF89a....")
    rc = predict([str(bad), "--camera", "300,300,160,120", "--detections", str(dets), "--url", server.http_url])
    assert rc == 1 and "unsupported_image_format" in capsys.readouterr().err
    rc = predict([str(image), "--camera", "300,300,160,120", "--detections", str(dets), "--url", server.http_url,
                  "--views", "4"])
    assert rc == 1 and "invalid_views" in capsys.readouterr().err


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_predict_sends_views_and_box_fit(server, inputs, capsys, transport):
    """--views and --box-fit travel with the request: the answer is the one the client library gets."""
    from pvit6d.client import GrpcPoseClient, HttpPoseClient

    image, dets = inputs
    where = ["--url", server.http_url] if transport == "http" else ["--grpc", server.grpc_target]
    assert predict([str(image), "--camera", "300,300,160,120", "--detections", str(dets), *where,
                    "--views", "5", "--box-fit", "false"]) == 0
    answer = json.loads(capsys.readouterr().out)
    client = HttpPoseClient(server.http_url) if transport == "http" else GrpcPoseClient(server.grpc_target)
    with client:
        want = client.estimate(image, (300, 300, 160, 120), json.loads(dets.read_text()), views=5, box_fit=False)
    for got, ref in zip(answer["poses"], want["poses"], strict=True):
        np.testing.assert_allclose(got["t"], ref["t"], rtol=1e-6)


def test_serve_refuses_invalid_settings_before_starting(capsys, tmp_path):
    parser = argparse.ArgumentParser()
    add_serve_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(tmp_path / "missing"), "--http-port", "70000"])
    assert run_serve(args) == 2
    err = capsys.readouterr().err
    assert "PVIT6D_CHECKPOINT" in err and "PVIT6D_HTTP_PORT" in err


def test_serve_without_a_checkpoint_needs_the_bundled_model(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr("pvit6d.inference.DEFAULT_CHECKPOINT", tmp_path / "weights" / "default")
    for key in [k for k in os.environ if k.startswith("PVIT6D_")]:
        monkeypatch.delenv(key)
    parser = argparse.ArgumentParser()
    add_serve_arguments(parser)
    assert run_serve(parser.parse_args([])) == 2
    assert "bundled default model is missing" in capsys.readouterr().err
