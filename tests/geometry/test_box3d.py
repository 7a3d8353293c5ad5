import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from pvit6d.geometry.box3d import (
    box_corners,
    box_volume,
    oriented_box_iou,
    oriented_box_ious,
    pose_box_iou,
    pose_box_ious,
)


def _halfspaces(R, t, box_min, box_size):
    """The 6 faces of the posed box as scipy half-spaces [n, b] meaning n.x + b <= 0."""
    rows = []
    lo, hi = R @ box_min + t, R @ (box_min + box_size) + t
    for axis in range(3):
        n = R[:, axis]
        rows += [np.r_[n, -n @ hi], np.r_[-n, n @ lo]]
    return np.array(rows)


def _oracle_iou(Ra, ta, Rb, tb, box_min, box_size):
    """Independent oracle: scipy half-space intersection + convex hull volume."""
    H = np.vstack((_halfspaces(Ra, ta, box_min, box_size), _halfspaces(Rb, tb, box_min, box_size)))
    A, b = H[:, :3], H[:, 3]
    res = linprog(np.r_[0, 0, 0, -1], A_ub=np.c_[A, np.linalg.norm(A, axis=1)], b_ub=-b,
                  bounds=[(None, None)] * 3 + [(0, None)])
    if res.status != 0 or res.x[3] < 1e-6:
        return 0.0
    inter = ConvexHull(HalfspaceIntersection(H, res.x[:3]).intersections).volume
    vol = float(np.prod(box_size))
    return inter / (2 * vol - inter)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.01, 2.0), st.floats(1.0, 80.0))
def test_iou_matches_halfspace_oracle(seed, rot_noise, shift):
    rng = np.random.default_rng(seed)
    box_min = -rng.uniform(10, 100, 3)
    box_size = rng.uniform(20, 200, 3)
    Ra = Rotation.random(random_state=rng).as_matrix()
    ta = rng.normal(0, 100, 3) + [0, 0, 800]
    Rb = Rotation.from_rotvec(rng.normal(0, rot_noise, 3)).as_matrix() @ Ra
    tb = ta + rng.normal(0, shift, 3)
    iou = pose_box_iou(Ra, ta, Rb, tb, box_min, box_size)
    assert abs(iou - _oracle_iou(Ra, ta, Rb, tb, box_min, box_size)) < 1e-9


def test_identical_boxes_have_iou_one():
    R = Rotation.random(random_state=1).as_matrix()
    assert pose_box_iou(R, [5, 6, 700], R, [5, 6, 700], [-10, -20, -30], [20, 40, 60]) == pytest.approx(1.0, abs=1e-12)


def test_a_90_degree_error_of_a_non_cubic_box_is_less_than_one():
    c = box_corners([-10, -20, -30], [20, 40, 60])
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    iou = oriented_box_iou(c, c @ Rz.T)
    # 20 x 40 x 60 rotated about z: the overlap is 20 x 20 x 60 of 48000 -> 24000 / (96000 - 24000)
    assert iou == pytest.approx(24000 / 72000, abs=1e-12)
    # An axis-aligned comparison would call this 1: the boxes' axis-aligned hulls are equal-sized.


def test_a_cube_rotated_by_its_symmetry_keeps_iou_one():
    c = box_corners([-10, -10, -10], [20, 20, 20])
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    assert oriented_box_iou(c, c @ Rz.T) == pytest.approx(1.0, abs=1e-12)


def test_disjoint_and_touching_boxes_have_iou_zero():
    c = box_corners([0, 0, 0], [10, 10, 10])
    assert oriented_box_iou(c, c + [100, 0, 0]) == 0.0
    assert oriented_box_iou(c, c + [10, 0, 0]) == pytest.approx(0.0, abs=1e-12)


def test_half_shift_gives_one_third():
    c = box_corners([0, 0, 0], [10, 10, 10])
    assert oriented_box_iou(c, c + [5, 0, 0]) == pytest.approx(1 / 3, abs=1e-12)


def test_volume_and_bad_size():
    assert box_volume(box_corners([0, 0, 0], [1, 2, 3])) == pytest.approx(6.0)
    with pytest.raises(ValueError, match="positive"):
        box_corners([0, 0, 0], [1, 0, 3])


def test_a_batch_matches_the_oracle_pair_by_pair():
    rng = np.random.default_rng(7)
    n = 40
    box_min, box_size = -rng.uniform(10, 100, (n, 3)), rng.uniform(20, 200, (n, 3))
    Ra = Rotation.random(n, random_state=rng).as_matrix()
    ta = rng.normal(0, 100, (n, 3)) + [0, 0, 800]
    Rb = Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))).as_matrix() @ Ra
    tb = ta + rng.normal(0, 30, (n, 3))
    got = pose_box_ious(Ra, ta, Rb, tb, box_min, box_size)
    want = [_oracle_iou(Ra[i], ta[i], Rb[i], tb[i], box_min[i], box_size[i]) for i in range(n)]
    assert got.shape == (n,)
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_special_cases_in_one_batch_do_not_affect_each_other():
    """Identical, symmetric, disjoint, touching, contained and generic pairs side by side."""
    cube = box_corners([-10, -10, -10], [20, 20, 20])
    brick = box_corners([-10, -20, -30], [20, 40, 60])
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    Rg = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    pairs = [(brick, brick), (cube, cube @ Rz.T), (cube, cube + [100, 0, 0]), (cube, cube + [20, 0, 0]),
             (cube, cube * 0.5), (brick, brick @ Rz.T), (brick, brick @ Rg.T + [3, 4, 5])]
    a = np.stack([p[0] for p in pairs]) + [0, 0, 700]
    b = np.stack([p[1] for p in pairs]) + [0, 0, 700]
    got = oriented_box_ious(a, b)
    assert got[:6] == pytest.approx([1.0, 1.0, 0.0, 0.0, 1 / 8, 24000 / 72000], abs=1e-12)
    assert got[6] == pytest.approx(oriented_box_iou(a[6], b[6]), abs=1e-15)
    assert 0.0 < got[6] < 1.0


def test_batched_shapes_are_checked():
    c = box_corners([0, 0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match=r"\(N, 8, 3\)"):
        oriented_box_ious(c, c)
    with pytest.raises(ValueError, match="positive"):
        pose_box_ious(np.eye(3)[None], np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)), [0, 0, 0], [1, -1, 1])


def test_nearly_coincident_and_nearly_touching_boxes():
    """Poses equal up to float32 rounding (a network's perfect prediction) give IoU 1, not a lost face;
    boxes side by side up to the same rounding give 0."""
    rng = np.random.default_rng(3)
    n = 300
    box_min, box_size = -rng.uniform(10, 100, (n, 3)), rng.uniform(20, 200, (n, 3))
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.normal(0, 200, (n, 3)) + [0, 0, 900]
    R32, t32 = R.astype(np.float32).astype(np.float64), t.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(pose_box_ious(R, t, R32, t32, box_min, box_size), 1.0, atol=1e-5)
    beside = t32 + np.einsum("nij,nj->ni", R32, box_size * [1, 0, 0])  # shifted by one box length along x
    np.testing.assert_allclose(pose_box_ious(R, t, R32, beside, box_min, box_size), 0.0, atol=1e-5)
