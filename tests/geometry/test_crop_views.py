"""Test-time crop views (pvit6d/geometry/crop_views.py): the view boxes and the combination of their poses."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pvit6d.geometry.crop_views import CropViews, combine_view_poses, view_boxes
from pvit6d.geometry.symmetry import symmetry_transforms
from tests.geometry.strategies import random_rotations

NO_SYMMETRY = (torch.eye(3, dtype=torch.float64)[None, None], torch.zeros((1, 1, 3), dtype=torch.float64))


def angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def combine(R: np.ndarray, t: np.ndarray, sym=NO_SYMMETRY) -> tuple[np.ndarray, np.ndarray]:
    """One detection's V views through the batched function."""
    R_c, t_c = combine_view_poses(torch.tensor(R)[None], torch.tensor(t)[None], *sym)
    return R_c[0].numpy(), t_c[0].numpy()


def test_view_boxes_keep_the_box_first_and_move_the_others_as_stated():
    bbox = np.array([100.0, 50.0, 40.0, 80.0])  # centre (120, 90)
    assert np.array_equal(view_boxes(bbox, CropViews(1)), bbox[None])
    boxes = view_boxes(bbox, CropViews(7, shift=0.1, scale=0.25))
    assert boxes.shape == (7, 4) and np.array_equal(boxes[0], bbox)
    centres = boxes[:, :2] + boxes[:, 2:] / 2
    assert np.allclose(centres[:3], [120.0, 90.0])  # the scaled ones keep the centre
    assert np.allclose(boxes[1:3, 2:], [[50.0, 100.0], [30.0, 60.0]])
    assert np.allclose(centres[3:], [[124.0, 90.0], [116.0, 90.0], [120.0, 98.0], [120.0, 82.0]])
    assert np.allclose(boxes[3:, 2:], [40.0, 80.0])
    assert len(view_boxes(bbox, CropViews(3))) == 3 and len(view_boxes(bbox, CropViews(5))) == 5


@pytest.mark.parametrize("kwargs", [{"count": 2}, {"count": 0}, {"count": 9}, {"count": 3, "shift": 0.0},
                                    {"count": 3, "scale": 0.5}, {"count": 7, "shift": -0.1}])
def test_views_refuse_counts_and_moves_they_do_not_support(kwargs):
    with pytest.raises(ValueError, match="test-time view"):
        CropViews(**kwargs)


def test_identical_views_give_the_pose_back():
    R = random_rotations(1, 1)[0]
    t = np.array([10.0, -20.0, 700.0])
    R_c, t_c = combine(np.repeat(R[None], 5, 0), np.repeat(t[None], 5, 0))
    assert np.allclose(R_c, R, atol=1e-12) and np.allclose(t_c, t)


def test_rotations_average_to_the_rotation_between_them_and_the_median_ignores_one_outlier():
    R0 = Rotation.from_euler("xyz", [30, 10, -40], degrees=True)
    turns = [Rotation.from_rotvec(np.radians(8) * np.array(a)) for a in
             [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (0, 0, 0)]]
    R = np.stack([(R0 * d).as_matrix() for d in turns[::-1]])  # view 0: R0 itself
    t = np.tile([0.0, 0.0, 800.0], (7, 1))
    t[3] = [500.0, -400.0, 2000.0]  # one crop far off
    R_c, t_c = combine(R, t)
    assert np.allclose(R_c, R0.as_matrix(), atol=1e-9)  # symmetric spread: the mean is the centre
    assert np.allclose(t_c, [0.0, 0.0, 800.0])
    assert np.allclose(R_c @ R_c.T, np.eye(3), atol=1e-12) and np.linalg.det(R_c) == pytest.approx(1.0)


def test_symmetric_copies_are_aligned_before_averaging():
    """Views that see a 180-degree-symmetric object turned by its symmetry (with an offset) are not averaged
    across the two copies: the result is view 0's pose, not a rotation half-way between."""
    info = {"symmetries_discrete": [[-1, 0, 0, 4.0, 0, -1, 0, -6.0, 0, 0, 1, 0, 0, 0, 0, 1]]}
    sym_R, sym_t = symmetry_transforms(info)  # identity and the turn about z through (2, -3, 0)
    R0 = Rotation.from_euler("xyz", [15, -25, 60], degrees=True).as_matrix()
    t0 = np.array([30.0, 5.0, 650.0])
    R = np.stack([R0, R0 @ sym_R[1], R0, R0 @ sym_R[1], R0 @ sym_R[1]])
    t = np.stack([t0, R0 @ sym_t[1] + t0, t0, R0 @ sym_t[1] + t0, R0 @ sym_t[1] + t0])
    sym = (torch.tensor(sym_R)[None], torch.tensor(sym_t)[None])
    R_c, t_c = combine(R, t, sym)
    assert np.allclose(R_c, R0, atol=1e-9) and np.allclose(t_c, t0)
    R_plain, _ = combine(R, t)  # without the symmetries the mean is far from either copy
    assert angle_deg(R_plain, R0) > 45.0


def test_batch_equals_one_by_one_and_shapes_are_checked():
    rng = np.random.default_rng(3)
    R = random_rotations(4, 2 * 3).reshape(2, 3, 3, 3)
    t = rng.normal(0.0, 100.0, (2, 3, 3)) + [0.0, 0.0, 900.0]
    sym = (torch.eye(3, dtype=torch.float64).expand(2, 1, 3, 3), torch.zeros((2, 1, 3), dtype=torch.float64))
    R_b, t_b = combine_view_poses(torch.tensor(R), torch.tensor(t), *sym)
    for b in range(2):
        R_1, t_1 = combine(R[b], t[b])
        assert np.allclose(R_b[b].numpy(), R_1, atol=1e-12) and np.allclose(t_b[b].numpy(), t_1)
    with pytest.raises(ValueError, match=r"R must be \(B, V, 3, 3\)"):
        combine_view_poses(torch.tensor(R[0]), torch.tensor(t[0]), *sym)
    with pytest.raises(ValueError, match="sym_R must be"):
        combine_view_poses(torch.tensor(R), torch.tensor(t), *NO_SYMMETRY)
