"""Test-time crop views (pvit6d/geometry/crop_views.py): the view boxes and the combination of their poses."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pvit6d.geometry.camera import project
from pvit6d.geometry.crop_views import CropViews, combine_view_poses, turn_crop_affine, undo_crop_turn, view_boxes
from pvit6d.geometry.roi import crop_affine
from pvit6d.geometry.rotation import matrix_to_rotation_6d, rotation_6d_to_matrix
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
    boxes, turns = view_boxes(bbox, CropViews(1))
    assert np.array_equal(boxes, bbox[None]) and np.array_equal(turns, [0.0])
    boxes, turns = view_boxes(bbox, CropViews(9, angle=20.0, scale=0.25, shift=0.1))
    assert boxes.shape == (9, 4) and np.array_equal(boxes[0], bbox)
    assert np.allclose(np.degrees(turns), [0, 20, -20, 0, 0, 0, 0, 0, 0])
    centres = boxes[:, :2] + boxes[:, 2:] / 2
    assert np.allclose(centres[:5], [120.0, 90.0]) and np.allclose(boxes[:3], bbox)  # turned and scaled: same centre
    assert np.allclose(boxes[3:5, 2:], [[50.0, 100.0], [30.0, 60.0]])
    assert np.allclose(centres[5:], [[124.0, 90.0], [116.0, 90.0], [120.0, 98.0], [120.0, 82.0]])
    assert np.allclose(boxes[5:, 2:], [40.0, 80.0])
    assert [len(view_boxes(bbox, CropViews(n))[0]) for n in (3, 5)] == [3, 5]


@pytest.mark.parametrize("kwargs", [{"count": 2}, {"count": 0}, {"count": 7}, {"count": 3, "shift": 0.0},
                                    {"count": 3, "scale": 0.5}, {"count": 9, "shift": -0.1},
                                    {"count": 3, "angle": 0.0}, {"count": 3, "angle": 90.0}])
def test_views_refuse_counts_and_moves_they_do_not_support(kwargs):
    with pytest.raises(ValueError, match="test-time view"):
        CropViews(**kwargs)


K = np.array([[572.4, 0.0, 325.3], [0.0, 572.4, 242.0], [0.0, 0.0, 1.0]])  # square pixels: a roll is a turn


def crop_points(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 2) image px -> (N, 2) crop px through a (2, 3) affine."""
    return uv @ A[:, :2].T + A[:, 2]


def test_a_turned_crop_shows_the_pose_rolled_about_the_ray_and_undo_turns_it_back():
    """With the RoI centre on the optical axis, a crop turned by a (turn_crop_affine) shows the model points
    of pose (R, t) where the unturned crop shows those of (Rz(a) R, Rz(a) t): the network sees R' = Rz(a) R.
    The SITP offset of an off-centre object turns by Rot2(a). undo_crop_turn maps both back."""
    S, side, a = 64, 150.0, np.radians(15.0)
    o = K[:2, 2]
    A = crop_affine(o, side, S)
    A_turned = turn_crop_affine(A, a, S)
    R = Rotation.from_euler("xyz", [30, -20, 45], degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 600.0])
    points = np.random.default_rng(0).uniform(-40, 40, (20, 3))
    Rz = Rotation.from_rotvec([0.0, 0.0, a]).as_matrix()
    seen = crop_points(A_turned, project(points @ R.T + t, K))
    assert np.allclose(seen, crop_points(A, project(points @ (Rz @ R).T + Rz @ t, K)), atol=1e-6)
    # the SITP offset d = (c - o) / side of an off-centre object's projected centre c
    c = o + np.array([12.0, -7.0])
    d = (c - o) / side
    d_seen = (crop_points(A_turned, c[None])[0] - (S - 1) / 2) / S
    assert np.allclose(d_seen, [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]] @ d)
    rot6d_seen = matrix_to_rotation_6d(torch.tensor(Rz @ R)[None])
    gamma_seen = torch.tensor([[d_seen[0], d_seen[1], 1.7]])
    rot6d, gamma = undo_crop_turn(rot6d_seen, gamma_seen, torch.tensor([a]), torch.tensor([[0.0, 0.0, 1.0]]))
    assert np.allclose(rotation_6d_to_matrix(rot6d)[0].numpy(), R, atol=1e-12)
    assert np.allclose(gamma[0].numpy(), [d[0], d[1], 1.7], atol=1e-12)
    # about another axis (an egocentric rotation rolls about the ray through the RoI centre)
    axis = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    R_axis = Rotation.from_rotvec(a * axis).as_matrix()
    rot6d, _ = undo_crop_turn(matrix_to_rotation_6d(torch.tensor(R_axis @ R)[None]), gamma_seen,
                              torch.tensor([a]), torch.tensor(axis)[None])
    assert np.allclose(rotation_6d_to_matrix(rot6d)[0].numpy(), R, atol=1e-12)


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
