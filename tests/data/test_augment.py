"""The crop augmentations: what each changes, that the ones added later draw nothing while off, and bad values."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvit6d.data.augment import AugmentConfig, color_augment, downscale, occlude_box_edge, paste_occluders
from pvit6d.data.dataset import RoiDataset, SampleConfig
from pvit6d.objects import ObjectRegistry
from tests.data.synthetic_bop import write_dataset

# every colour step off, so that one field at a time can be switched on
QUIET = AugmentConfig(color_prob=0.0, blur_prob=0.0, noise_prob=0.0, dropout_prob=0.0)


def _checkerboard(S: int = 64, cell: int = 2) -> np.ndarray:
    yy, xx = np.mgrid[:S, :S]
    board = (((yy // cell) + (xx // cell)) % 2 * 200 + 30).astype(np.uint8)
    return np.repeat(board[..., None], 3, axis=2)


def _state(rng: np.random.Generator) -> dict:
    return rng.bit_generator.state


def test_the_added_steps_draw_nothing_and_change_nothing_while_off() -> None:
    crop, image = _checkerboard(), np.full((120, 160, 3), 90, np.uint8)
    rng = np.random.default_rng(3)
    before = _state(rng)
    assert downscale(crop, AugmentConfig(), rng) is crop
    assert paste_occluders(crop, image, AugmentConfig(), rng) is crop
    bbox = np.array([10.0, 20.0, 30.0, 40.0])
    out, box = occlude_box_edge(image, bbox, np.zeros((0, 4)), AugmentConfig(), rng)
    assert out is image and box is bbox
    assert _state(rng) == before  # a run configured before these fields existed draws the same numbers
    # with gamma and sharpening off, the colour step draws as many numbers as with the fields left out
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    out_a = color_augment(crop, AugmentConfig(), a)
    out_b = color_augment(crop, dataclasses.replace(AugmentConfig(), gamma=0.0, sharpen_prob=0.0), b)
    assert np.array_equal(out_a, out_b) and _state(a) == _state(b)


def test_downscale_removes_fine_detail_and_keeps_the_shape() -> None:
    crop = _checkerboard(cell=1)
    out = downscale(crop, dataclasses.replace(QUIET, downscale_prob=1.0, downscale_min=0.5), np.random.default_rng(0))
    assert out.shape == crop.shape and out.dtype == np.uint8
    assert out.std() < 0.5 * crop.std()  # a one-pixel checkerboard averages out at a lower resolution
    assert abs(float(out.mean()) - float(crop.mean())) < 10  # the mean brightness stays


def test_occluders_are_cut_from_the_image_and_cover_part_of_the_crop() -> None:
    crop = np.zeros((64, 64, 3), np.uint8)
    image = np.zeros((100, 150, 3), np.uint8)
    image[..., 0], image[..., 1] = 200, 17  # one colour the crop does not have
    cfg = dataclasses.replace(QUIET, occluder_prob=1.0, occluder_max_frac=0.5)
    for seed in range(20):
        out = paste_occluders(crop, image, cfg, np.random.default_rng(seed))
        changed = out.any(axis=2)
        assert 0 < changed.mean() <= 2 * 0.5**2  # at most two patches of at most half the side each
        assert np.all(out[changed] == (200, 17, 0)) and not crop.any()  # image pixels; the input is untouched


def test_gamma_bends_the_tone_curve_and_keeps_the_order_of_grey_levels() -> None:
    ramp = np.repeat(np.repeat(np.arange(0, 256, 4, dtype=np.uint8)[None, :, None], 64, 0), 3, 2)
    cfg = dataclasses.replace(QUIET, color_prob=1.0, brightness=0.0, contrast=0.0, saturation=0.0,
                              channel_gain=0.0, hue=0.0, gamma=0.5)
    outs = [color_augment(ramp, cfg, np.random.default_rng(s))[0, :, 0].astype(int) for s in range(10)]
    assert any(np.abs(o - ramp[0, :, 0]).max() > 10 for o in outs)
    assert all(np.all(np.diff(o) >= 0) and o[0] == 0 and o[-1] >= 240 for o in outs)  # 252 stays near the top


def test_sharpening_overshoots_at_an_edge() -> None:
    step = np.full((32, 32, 3), 60, np.uint8)
    step[:, 16:] = 180
    out = color_augment(step, dataclasses.replace(QUIET, sharpen_prob=1.0), np.random.default_rng(1))
    assert out.max() > 180 and out.min() < 60  # the unsharp mask brightens one side and darkens the other
    assert np.abs(out[:, :8].astype(int) - 60).max() <= 1  # away from the edge nothing changes (float rounding)


@pytest.mark.parametrize(
    ("field", "value"),
    [("occluder_prob", 1.5), ("sharpen_prob", -0.1), ("downscale_prob", 2.0), ("gamma", -0.2),
     ("downscale_min", 0.0), ("occluder_max_frac", 1.2), ("edge_occluder_prob", 1.1),
     ("edge_occluder_max_cut", 0.9)],
)
def test_out_of_range_values_are_refused_with_the_field_named(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        AugmentConfig(**{field: value})


def test_the_dataset_pastes_occluders_from_its_own_image_deterministically(tmp_path: Path) -> None:
    written = write_dataset(tmp_path, n_images=2)
    rng = np.random.default_rng(0)
    for path in sorted((written["scene_dir"] / "rgb").iterdir()):
        cv2.imwrite(str(path), rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    objects = ObjectRegistry.from_models_dir(tmp_path / "models", load_meshes=False)
    base = SampleConfig(input_size=32, fp_wrong_class=0.0, fp_background=0.0, aug=QUIET)
    plain = RoiDataset([tmp_path / "test"], objects, base, seed=1)
    occluded = RoiDataset([tmp_path / "test"], objects,
                          dataclasses.replace(base, aug=dataclasses.replace(QUIET, occluder_prob=1.0)), seed=1)
    a, b, again = plain[0]["image"], occluded[0]["image"], occluded[0]["image"]
    assert not np.array_equal(a.numpy(), b.numpy()) and np.array_equal(b.numpy(), again.numpy())
    assert np.array_equal(plain[0]["gamma"].numpy(), occluded[0]["gamma"].numpy())  # the targets stay


def test_an_edge_occluder_covers_what_it_cuts_from_the_box_and_leaves_the_rest() -> None:
    """A noise-textured object on grey: the box loses at most edge_occluder_max_cut of one extent, every pixel
    it loses is painted over (a resized texture does not reproduce the noise in place), and some of the object
    is still seen inside the cut box."""
    image = np.full((240, 320, 3), 120, np.uint8)
    image[80:160, 100:200] = np.random.default_rng(0).integers(0, 256, (80, 100, 3), dtype=np.uint8)
    image[20:60, 250:300] = (255, 0, 0)  # a neighbour
    bbox, others = np.array([100.0, 80.0, 100.0, 80.0]), np.array([[250.0, 20.0, 50.0, 40.0]])
    cfg = dataclasses.replace(QUIET, edge_occluder_prob=1.0, edge_occluder_max_cut=0.5)
    cut_any = 0
    for seed in range(30):
        out, box = occlude_box_edge(image, bbox, others, cfg, np.random.default_rng(seed))
        assert out is not image and out.shape == image.shape
        x, y, w, h = box
        assert x >= 100 and y >= 80 and x + w <= 200 and y + h <= 160  # inside the old box
        assert (w == 100 or h == 80) and w >= 50 and h >= 40  # one axis cut, by at most half
        kept = np.all(out == image, axis=2)
        lost = np.zeros_like(kept)
        lost[80:160, 100:200] = True
        lost[int(np.floor(y)):int(np.ceil(y + h)), int(np.floor(x)):int(np.ceil(x + w))] = False
        assert not kept[lost].any()  # what the box lost is covered
        assert kept[int(np.ceil(y)):int(y + h), int(np.ceil(x)):int(x + w)].mean() > 0.2  # the rest is partly seen
        cut_any += w * h < 0.95 * 100 * 80
    assert cut_any >= 15  # most draws cut the box noticeably


def test_the_dataset_cuts_the_box_and_its_targets_follow(tmp_path: Path) -> None:
    """With an edge occluder the sample's crop geometry comes from the cut box, the pose targets stay, and the
    visible fraction the depth loss weighs by drops by the share of the box that was cut."""
    write_dataset(tmp_path, n_images=2)
    objects = ObjectRegistry.from_models_dir(tmp_path / "models", load_meshes=False)
    still = dataclasses.replace(QUIET, box_shift=0.0, box_scale=0.0)
    base = SampleConfig(input_size=32, fp_wrong_class=0.0, fp_background=0.0, aug=still)
    plain = RoiDataset([tmp_path / "test"], objects, base, seed=1)
    cut = RoiDataset([tmp_path / "test"], objects, dataclasses.replace(
        base, aug=dataclasses.replace(base.aug, edge_occluder_prob=1.0)), seed=1)
    changed = 0
    for i in range(len(plain)):
        a, b = plain[i], cut[i]
        assert np.array_equal(a["R"].numpy(), b["R"].numpy()) and np.array_equal(a["t"].numpy(), b["t"].numpy())
        assert float(b["side"]) <= float(a["side"]) + 1e-9
        changed += not np.allclose(a["center"].numpy(), b["center"].numpy())
        assert np.array_equal(b["image"].numpy(), cut[i]["image"].numpy())  # deterministic
        inst = plain.instances[i]
        info = plain.scenes[(inst.split, inst.scene_id)].gt_info[inst.im_id][inst.gt_index]
        assert float(a["visib_fract"]) == pytest.approx(info.visib_fract, abs=1e-6)
        box_share = (float(b["side"]) / float(a["side"])) ** 2  # square RoIs: side ratio ~ box extent ratio
        assert float(b["visib_fract"]) <= float(a["visib_fract"]) + 1e-6
        if box_share < 0.999:
            assert float(b["visib_fract"]) < float(a["visib_fract"])
    assert changed > 0
