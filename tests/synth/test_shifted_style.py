"""The shifted rendering style: the same scenes and annotations as the default style, another look (photo
backgrounds, spot lights, a sensor model), deterministic by seed; its parts on their own."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvit6d.synth.generate import generate_dataset
from pvit6d.synth.options import InvalidSynthOptionError, make_options
from pvit6d.synth.scene_sampling import sample_scene
from pvit6d.synth.shifted_style import PHOTOS, photo_background, sensor_degrade, spot_light_poses

pytest.importorskip("skimage", reason="the shifted style's photographs come with scikit-image (render extra)")


def test_photo_backgrounds_cover_the_image_and_depend_on_the_seed_only():
    a = photo_background(np.random.default_rng(3), 480, 640)
    b = photo_background(np.random.default_rng(3), 480, 640)
    c = photo_background(np.random.default_rng(4), 480, 640)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8 and np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.std() > 5  # a photograph, not a flat fill
    assert len(PHOTOS) >= 15


def test_spot_lights_point_at_the_scene():
    for position, direction in spot_light_poses(np.random.default_rng(0), 800.0, 20):
        assert np.isclose(np.linalg.norm(direction), 1.0)
        to_scene = np.array([0.0, 0.0, 800.0]) - position
        assert direction @ to_scene / np.linalg.norm(to_scene) > 0.9  # aimed within about 25 degrees


def test_the_shifted_style_samples_spot_lights_and_keeps_the_default_style_as_it_was():
    shifted, default = make_options(style="shifted"), make_options()
    spec = sample_scene(np.random.default_rng(1), [50.0, 60.0], [1.0], shifted)
    assert spec.lights and all(light.kind == "spot" and light.direction is not None for light in spec.lights)
    plain = sample_scene(np.random.default_rng(1), [50.0, 60.0], [1.0], default)
    assert all(light.kind in ("directional", "point") for light in plain.lights)
    # the scene itself (objects and their poses) does not depend on the style
    placed = [(o.model_index, o.t.tolist()) for o in spec.objects]
    assert placed == [(o.model_index, o.t.tolist()) for o in plain.objects]
    with pytest.raises(InvalidSynthOptionError, match="style must be one of"):
        make_options(style="cartoon")


def test_the_sensor_model_adds_signal_dependent_noise_and_vignetting():
    flat = np.full((120, 160, 3), 200, np.uint8)
    out = sensor_degrade(flat, np.random.default_rng(0))
    assert out.shape == flat.shape and out.dtype == np.uint8
    centre, corner = out[50:70, 70:90].astype(float), out[:15, :15].astype(float)
    assert corner.mean() < centre.mean() - 5  # vignetting
    assert centre.std() > 1  # noise
    dark = sensor_degrade(np.full((120, 160, 3), 10, np.uint8), np.random.default_rng(0))[50:70, 70:90]
    assert dark.astype(float).std() < centre.std()  # shot noise grows with the signal


@pytest.mark.render
def test_a_shifted_split_has_the_default_splits_annotations_and_another_look(demo_models_dir: Path, tmp_path):
    kwargs = {"images": 3, "split": "test", "seed": 5, "workers": 1, "progress": False, "images_per_scene": 3}
    plain = generate_dataset([demo_models_dir], tmp_path / "plain", **kwargs)
    shifted = generate_dataset([demo_models_dir], tmp_path / "shifted", style="shifted", **kwargs)
    for name in ("scene_gt.json", "scene_camera.json"):
        assert json.loads((plain / "test/000000" / name).read_text()) == \
            json.loads((shifted / "test/000000" / name).read_text())
    a = cv2.imread(str(plain / "test/000000/rgb/000000.jpg"))
    b = cv2.imread(str(shifted / "test/000000/rgb/000000.jpg"))
    assert a.shape == b.shape and np.abs(a.astype(int) - b.astype(int)).mean() > 10
