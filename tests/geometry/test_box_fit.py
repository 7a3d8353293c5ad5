"""The box fit (pvit6d/geometry/box_fit.py): what it does with tight, occluded, border-cut and missing boxes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pvit6d.geometry.box3d import box_corners
from pvit6d.geometry.box_fit import BoxFit, fit_translation_to_box
from pvit6d.geometry.camera import project

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])  # LM-O's camera
SIZE = (640, 480)
POINTS = box_corners(np.array([-40.0, -30.0, -20.0]), np.array([80.0, 60.0, 40.0]))  # (8, 3) mm


def projected_box(R: np.ndarray, t: np.ndarray, points: np.ndarray = POINTS) -> np.ndarray:
    """(4,) x, y, w, h px of the object's projection."""
    uv = project(points @ R.T + t, K)
    lo, hi = uv.min(0), uv.max(0)
    return np.concatenate([lo, hi - lo])


def fit(R, t, bbox, params=BoxFit(), points=POINTS, valid=None, amodal=None) -> np.ndarray:
    """One RoI through the batched function."""
    B = 1
    valid = np.ones(len(points), bool) if valid is None else valid
    out = fit_translation_to_box(
        torch.tensor(R)[None], torch.tensor(t)[None], torch.tensor(K).expand(B, 3, 3),
        torch.tensor(bbox, dtype=torch.float64)[None], torch.tensor(SIZE, dtype=torch.float64)[None],
        torch.tensor(points)[None], torch.tensor(valid)[None], params,
        None if amodal is None else torch.tensor(amodal, dtype=torch.float64)[None],
    )
    return out[0].numpy()


@pytest.fixture
def pose() -> tuple[np.ndarray, np.ndarray]:
    R = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    return R, np.array([40.0, -25.0, 800.0])


def test_a_tight_box_and_the_right_rotation_give_back_the_depth_and_centre(pose):
    R, t_gt = pose
    bbox = projected_box(R, t_gt)
    t_est = t_gt * np.array([1.0, 1.0, 1.25]) + np.array([6.0, -4.0, 0.0])  # 25 % too far, 7 mm aside
    t_fit = fit(R, t_est, bbox, BoxFit(weight=1.0))
    assert abs(t_est[2] - t_gt[2]) / t_gt[2] > 0.2
    assert abs(t_fit[2] - t_gt[2]) / t_gt[2] < 0.01  # the 1/z scaling is exact up to perspective
    assert np.linalg.norm(t_fit[:2] - t_gt[:2]) < 1.0
    assert np.allclose(projected_box(R, t_fit), bbox, atol=1.0)


def test_the_weight_moves_the_depth_part_of_the_way_geometrically(pose):
    R, t_gt = pose
    bbox = projected_box(R, t_gt)
    t_est = t_gt * np.array([1.0, 1.0, 1.21])
    full = fit(R, t_est, bbox, BoxFit(weight=1.0))[2] / t_est[2]
    half = fit(R, t_est, bbox, BoxFit(weight=0.5))[2] / t_est[2]
    assert half == pytest.approx(full**0.5, rel=1e-6)


def test_weight_zero_keeps_the_depth_and_only_moves_the_centre_onto_the_box(pose):
    R, t_gt = pose
    t_est = t_gt * np.array([1.0, 1.0, 1.3]) + np.array([15.0, 10.0, 0.0])
    bbox = projected_box(R, t_gt)
    t_fit = fit(R, t_est, bbox, BoxFit(weight=0.0))
    assert t_fit[2] == pytest.approx(t_est[2], abs=1e-9)
    # at that depth the projection is the smaller one, so it is centred on the box
    px, py, pw, ph = projected_box(R, t_fit)
    assert px + pw / 2 == pytest.approx(bbox[0] + bbox[2] / 2, abs=0.05)
    assert py + ph / 2 == pytest.approx(bbox[1] + bbox[3] / 2, abs=0.05)
    assert fit(R, t_fit, bbox, BoxFit(weight=0.0)) == pytest.approx(t_fit, abs=0.01)  # ~fixed point


def test_an_occluded_side_is_not_taken_for_a_farther_object(pose):
    """A box cut short in x by an occluder: the y axis (not cut) sets the depth, so the object is not
    pushed away; the disagreeing aspect ratios lower the weight, so it moves less than when unoccluded."""
    R, t_gt = pose
    x, y, w, h = projected_box(R, t_gt)
    occluded = np.array([x, y, 0.6 * w, h])  # its right 40 % hidden
    t_est = t_gt * np.array([1.0, 1.0, 1.2])
    t_occ = fit(R, t_est, occluded, BoxFit(weight=1.0))
    t_free = fit(R, t_est, np.array([x, y, w, h]), BoxFit(weight=1.0))
    assert t_gt[2] <= t_occ[2] + 1e-6 <= t_est[2] + 1e-6  # toward the truth, never farther out
    assert abs(t_free[2] - t_gt[2]) < abs(t_occ[2] - t_gt[2])
    # the projection at the new depth still contains the visible box along x
    px, _, pw, _ = projected_box(R, t_occ)
    assert px <= x + 0.5 and px + pw >= x + 0.6 * w - 0.5


def test_the_amodal_extensions_fit_the_projection_to_the_whole_box(pose):
    """A box whose right 40 % is hidden, with the extension that gives back the whole box: the depth comes back
    as from the unoccluded box, where the visible box alone leaves it too far."""
    R, t_gt = pose
    whole = projected_box(R, t_gt)
    x, y, w, h = whole
    visible = np.array([x, y, 0.6 * w, h])
    t_est = t_gt * np.array([1.0, 1.0, 1.2])
    t_whole = fit(R, t_est, visible, BoxFit(weight=1.0), amodal=[0.0, 0.0, 0.4 / 0.6, 0.0])
    assert t_whole == pytest.approx(fit(R, t_est, whole, BoxFit(weight=1.0)), abs=1e-6)
    assert abs(t_whole[2] - t_gt[2]) / t_gt[2] < 0.01
    assert abs(fit(R, t_est, visible, BoxFit(weight=1.0))[2] - t_gt[2]) / t_gt[2] > 0.02
    # zero (or negative) extensions are the visible box itself
    assert fit(R, t_est, visible, amodal=[0.0, -0.2, 0.0, 0.0]) == pytest.approx(fit(R, t_est, visible), abs=1e-9)


def test_the_whole_box_is_cut_to_the_image_and_the_border_read_from_the_visible_box(pose):
    R, _ = pose
    t_gt = np.array([-390.0, 0.0, 700.0])
    x, y, w, h = projected_box(R, t_gt)
    visible = np.array([0.0, y, x + w, 0.7 * h])  # cut by the left border, its bottom 30 % hidden
    t_est = t_gt * np.array([1, 1, 1.2])
    far_left = fit(R, t_est, visible, BoxFit(weight=1.0), amodal=[5.0, 0.0, 0.0, 0.3 / 0.7])
    assert far_left == pytest.approx(fit(R, t_est, visible, BoxFit(weight=1.0), amodal=[0.0, 0.0, 0.0, 0.3 / 0.7]))
    assert abs(far_left[2] - t_gt[2]) / t_gt[2] < 0.02  # the y axis, made whole, sets the depth


def test_a_box_cut_by_the_border_on_both_axes_is_left_alone(pose):
    R, _ = pose
    t = np.array([-360.0, -280.0, 600.0])  # top-left corner of the image
    x, y, w, h = projected_box(R, t)
    bbox = np.array([0.0, 0.0, x + w, y + h])  # what is visible of it: from the border on
    assert x < 0 and y < 0
    assert np.allclose(fit(R, t * np.array([1, 1, 1.3]), bbox, BoxFit(weight=1.0)), t * np.array([1, 1, 1.3]))


def test_a_box_cut_on_one_axis_fits_with_the_other(pose):
    R, _ = pose
    t_gt = np.array([-390.0, 0.0, 700.0])
    x, y, w, h = projected_box(R, t_gt)
    assert x < 0
    bbox = np.array([0.0, y, x + w, h])  # cut by the left border: x is not used
    t_fit = fit(R, t_gt * np.array([1, 1, 1.2]), bbox, BoxFit(weight=1.0))
    assert abs(t_fit[2] - t_gt[2]) / t_gt[2] < 0.02


def test_an_object_without_hull_points_keeps_its_translation(pose):
    R, t_gt = pose
    t_est = t_gt * np.array([1.0, 1.0, 1.3])
    out = fit(R, t_est, projected_box(R, t_gt), BoxFit(weight=1.0), valid=np.zeros(len(POINTS), bool))
    assert np.allclose(out, t_est)


def test_a_batch_gives_what_each_roi_gives_alone_whatever_its_padding():
    rng = np.random.default_rng(3)
    Rs = Rotation.random(4, random_state=rng).as_matrix()
    ts = np.stack([rng.uniform(-80, 80, 4), rng.uniform(-60, 60, 4), rng.uniform(500, 1100, 4)], 1)
    boxes = np.stack([projected_box(R, t * np.array([1, 1, 0.9])) for R, t in zip(Rs, ts, strict=True)])
    boxes[1, 2] *= 0.7  # one occluded
    padded = np.concatenate([POINTS, np.full((5, 3), 1e4)])  # padding far outside, masked off
    valid = np.concatenate([np.ones(8, bool), np.zeros(5, bool)])
    batch = fit_translation_to_box(
        torch.tensor(Rs), torch.tensor(ts), torch.tensor(K).expand(4, 3, 3), torch.tensor(boxes),
        torch.tensor([SIZE] * 4, dtype=torch.float64), torch.tensor(padded).expand(4, -1, -1),
        torch.tensor(valid).expand(4, -1),
    ).numpy()
    for i in range(4):
        assert np.allclose(batch[i], fit(Rs[i], ts[i], boxes[i]), atol=1e-9)


@pytest.mark.parametrize("kwargs", [{"weight": -0.1}, {"weight": 1.5}, {"aspect_tolerance": 0.0}])
def test_parameters_out_of_range_are_refused(kwargs):
    with pytest.raises(ValueError, match="box fit"):
        BoxFit(**kwargs)
