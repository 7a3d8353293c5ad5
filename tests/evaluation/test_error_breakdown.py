"""The error breakdown on hand-made poses: each part of the error lands where it belongs."""

from __future__ import annotations

import numpy as np
import pytest

from pvit6d.evaluation.error_breakdown import format_breakdown, pose_errors, summarize, symmetric_rotation_angle
from pvit6d.objects import ObjectInfo

# A 100 x 60 x 20 mm box (diameter 118.3 mm); its 8 corners are the mesh vertices.
SIZE = np.array([100.0, 60.0, 20.0])
CORNERS = np.array([[x, y, z] for x in (-50, 50) for y in (-30, 30) for z in (-10, 10)], float)
DIAMETER = float(np.linalg.norm(SIZE))
INFO = {"diameter": DIAMETER, "min_x": -50, "min_y": -30, "min_z": -10, "size_x": 100, "size_y": 60, "size_z": 20}
R_Z180 = np.diag([-1.0, -1.0, 1.0])


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@pytest.fixture
def plain() -> ObjectInfo:
    return ObjectInfo.from_model_info(1, INFO, vertices=CORNERS)


@pytest.fixture
def symmetric() -> ObjectInfo:
    sym = np.eye(4)
    sym[:3, :3] = R_Z180
    return ObjectInfo.from_model_info(2, {**INFO, "symmetries_discrete": [sym.reshape(-1).tolist()]}, vertices=CORNERS)


T_GT = np.array([20.0, -10.0, 800.0])


def test_a_perfect_pose_has_no_error(plain):
    e = pose_errors(plain, np.eye(3), T_GT, np.eye(3), T_GT)
    assert (e.lateral_d, e.depth_d) == (0.0, 0.0) and e.rotation_deg == pytest.approx(0.0, abs=1e-6)
    assert e.passes_with_gt_t and e.passes_with_gt_R


def test_a_depth_error_is_depth_only(plain):
    e = pose_errors(plain, np.eye(3), T_GT + [0, 0, 0.2 * DIAMETER], np.eye(3), T_GT)
    assert e.depth_d == pytest.approx(0.2) and e.lateral_d == pytest.approx(0.0)
    assert e.passes_with_gt_t and not e.passes_with_gt_R


def test_a_lateral_error_is_lateral_only(plain):
    e = pose_errors(plain, np.eye(3), T_GT + [0.03 * DIAMETER, 0.04 * DIAMETER, 0], np.eye(3), T_GT)
    assert e.lateral_d == pytest.approx(0.05) and e.depth_d == pytest.approx(0.0)
    assert e.passes_with_gt_R  # 0.05 d < 0.1 d


def test_a_rotation_error_is_rotation_only_and_symmetries_are_taken_out(plain, symmetric):
    e = pose_errors(plain, rot_z(30), T_GT, np.eye(3), T_GT)
    assert e.rotation_deg == pytest.approx(30.0) and e.lateral_d == 0.0 and e.depth_d == 0.0
    assert e.passes_with_gt_R and not e.passes_with_gt_t
    assert symmetric_rotation_angle(plain, R_Z180, np.eye(3)) == pytest.approx(180.0)
    assert symmetric_rotation_angle(symmetric, R_Z180, np.eye(3)) == pytest.approx(0.0, abs=1e-6)
    assert symmetric_rotation_angle(symmetric, rot_z(170), np.eye(3)) == pytest.approx(10.0)
    assert pose_errors(symmetric, R_Z180, T_GT, np.eye(3), T_GT).passes_with_gt_t  # ADD-S


def test_summaries_give_medians_and_recalls_per_object_and_overall(plain, symmetric):
    errors = [pose_errors(plain, np.eye(3), T_GT + [0, 0, dz * DIAMETER], np.eye(3), T_GT) for dz in (0.0, 0.05, 0.3)]
    errors.append(pose_errors(symmetric, rot_z(90), T_GT, np.eye(3), T_GT))
    s = summarize(errors, {1: 4, 2: 1})
    one, two = s["per_object"]["1"], s["per_object"]["2"]
    assert (one["n_targets"], one["n_with_estimate"]) == (4, 3)
    assert one["median_depth_d"] == pytest.approx(0.05) and one["median_rotation_deg"] == pytest.approx(0.0, abs=1e-4)
    assert one["recall_with_gt_R"] == pytest.approx(100 * 2 / 3, abs=0.01) and one["recall_with_gt_t"] == 100.0
    assert two["median_rotation_deg"] == pytest.approx(90.0) and two["recall_with_gt_t"] == 0.0
    assert s["all"]["n_targets"] == 5 and s["all"]["n_with_estimate"] == 4
    assert s["all"]["recall_with_gt_R"] == 75.0
    assert one["flipped_pct"] == 0.0 and two["flipped_pct"] == 0.0  # 90 degrees is not beyond FLIP_DEG
    table = format_breakdown(s)
    assert table.splitlines()[-1].split()[0] == "all" and len(table.splitlines()) == 4


def test_flips_count_past_90_degrees_after_the_symmetries(plain, symmetric):
    turns = (10, 95, 180, 120)  # about z; the symmetric box is the same object turned by 180
    s = summarize([pose_errors(o, rot_z(a), T_GT, np.eye(3), T_GT) for o in (plain, symmetric) for a in turns],
                  {1: 5, 2: 4})
    assert s["per_object"]["1"]["flipped_pct"] == 75.0  # 95, 180 and 120 degrees
    assert s["per_object"]["2"]["flipped_pct"] == 0.0  # 10, 85, 0 and 60 degrees from a symmetric pose
    assert s["all"]["flipped_pct"] == 37.5 and "flipped" in format_breakdown(s)


def test_the_depth_bias_is_signed_and_split_by_visible_fraction(plain):
    cases = [(0.3, +0.10), (0.4, +0.06), (0.7, -0.02), (0.95, 0.0), (1.0, +0.01), (0.9, -0.01)]  # (visib, dz/z)
    errors = [pose_errors(plain, np.eye(3), T_GT * [1, 1, 1 + dz], np.eye(3), T_GT, visib) for visib, dz in cases]
    assert errors[0].depth_rel == pytest.approx(0.10) and errors[2].depth_rel == pytest.approx(-0.02)
    s = summarize(errors, {1: 6})
    low, mid, high = s["all"]["depth_bias_by_visib"]
    assert (low["n"], mid["n"], high["n"]) == (2, 1, 3)  # 0.9 opens the last band, which holds 1.0
    assert low["median_depth_rel"] == pytest.approx(0.08) and mid["median_depth_rel"] == pytest.approx(-0.02)
    assert high["median_depth_rel"] == pytest.approx(0.0)
    assert "+8.00%" in format_breakdown(s)
    unknown = summarize([pose_errors(plain, np.eye(3), T_GT, np.eye(3), T_GT)], {1: 1})
    assert "depth_bias_by_visib" not in unknown["all"]  # only where every target's visible fraction is known


def test_an_object_without_an_estimate_has_no_medians(plain):
    s = summarize([], {1: 2})
    assert s["per_object"]["1"]["n_with_estimate"] == 0 and s["per_object"]["1"]["median_depth_d"] is None
    assert "-" in format_breakdown(s)


def test_it_needs_the_mesh_vertices():
    with pytest.raises(ValueError, match="vertices"):
        pose_errors(ObjectInfo.from_model_info(3, INFO), np.eye(3), T_GT, np.eye(3), T_GT)
