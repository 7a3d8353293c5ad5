"""BOP19 results CSV: exact round trip, strict reader with line/field errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pvit6d.data.results import (
    HEADER,
    InvalidRotationError,
    ResultRow,
    ResultsFormatError,
    check_rotation,
    format_results_csv,
    read_results_csv,
    write_results_csv,
)

R0 = "1 0 0 0 1 0 0 0 1"
GOOD = f"2,3,5,0.5,{R0},1 2 1000,0.25"


def _estimate(seed: int, scene_id=1, im_id=0, obj_id=1, time=-1.0) -> ResultRow:
    rng = np.random.default_rng(seed)
    return ResultRow(
        scene_id,
        im_id,
        obj_id,
        float(rng.random()),
        Rotation.random(random_state=rng).as_matrix(),
        rng.normal(size=3) * 300,
        time,
    )


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6), time=st.sampled_from([-1.0, 0.0, 0.123456789]))
def test_write_read_round_trip_is_exact(tmp_path_factory, seed, n, time):
    ests = [_estimate(seed + k, im_id=k % 2, obj_id=k, time=time) for k in range(n)]
    path = write_results_csv(tmp_path_factory.mktemp("csv") / "r.csv", ests)
    assert path.read_text().splitlines()[0] == HEADER
    back = read_results_csv(path)
    assert len(back) == n
    for a, b in zip(ests, back, strict=True):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (
            b.scene_id,
            b.im_id,
            b.obj_id,
            b.score,
            b.time,
        )
        np.testing.assert_array_equal(a.R, b.R)  # row-major, full precision
        np.testing.assert_array_equal(a.t, b.t)


def test_rows_are_row_major():
    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    line = format_results_csv(
        [{"scene_id": 1, "im_id": 2, "obj_id": 3, "score": 1.0, "R": R, "t": [1, 2, 3]}]
    )
    r_field = line.splitlines()[1].split(",")[4]
    np.testing.assert_allclose([float(v) for v in r_field.split()][:3], R[0])


def test_writer_enforces_one_time_per_image(tmp_path):
    ests = [_estimate(0, time=0.5), _estimate(1, obj_id=2, time=0.7)]
    with pytest.raises(
        ResultsFormatError, match=r"estimate 1: field 'time' is 0\.7 but estimate 0 gives 0\.5"
    ):
        write_results_csv(tmp_path / "r.csv", ests)
    assert not (tmp_path / "r.csv").exists()
    with pytest.raises(InvalidRotationError, match="estimate 0: rotation has det -1"):
        write_results_csv(
            tmp_path / "r.csv",
            [{"scene_id": 1, "im_id": 1, "obj_id": 1, "score": 1, "R": -np.eye(3), "t": [0, 0, 1]}],
        )


def _read(tmp_path, *lines, header=HEADER):
    path = tmp_path / "r.csv"
    path.write_text("\n".join(([header] if header is not None else []) + list(lines)) + "\n")
    return read_results_csv(path)


def test_good_file_and_trailing_blank_lines(tmp_path):
    (est,) = _read(tmp_path, GOOD, "", "")
    assert (est.scene_id, est.im_id, est.obj_id, est.score, est.time) == (2, 3, 5, 0.5, 0.25)
    np.testing.assert_array_equal(est.t, [1, 2, 1000])
    assert _read(tmp_path, f"2,3,5,0.5,{R0},1 2 1000,-1")[0].time == -1.0


@pytest.mark.parametrize(
    ("bad", "field", "message"),
    [
        (
            f"2,3,5,0.5,{R0},1 2 1000",
            "time",
            r"expected 7 comma-separated fields .*got 6: field 'time' is missing",
        ),
        (f"2,3,5,0.5,{R0},1 2 1000,0.25,extra", "time", r"expected 7 .*got 8: extra text after field 'time'"),
        (f"2,x,5,0.5,{R0},1 2 1000,0.25", "im_id", "field 'im_id' must be an integer, got 'x'"),
        (f"2,3,5,abc,{R0},1 2 1000,0.25", "score", "field 'score' has a value that is not a number"),
        (
            "2,3,5,0.5,1 0 0 0 1 0 0 0,1 2 1000,0.25",
            "R",
            "field 'R' must hold 9 space-separated numbers, got 8",
        ),
        ("2,3,5,0.5,1 0 0 0 1 0 0 0 1e,1 2 1000,0.25", "R", "field 'R' has a value that is not a number"),
        ("2,3,5,0.5,2 0 0 0 1 0 0 0 1,1 2 1000,0.25", "R", "field 'R': rotation is not orthonormal"),
        ("2,3,5,0.5,-1 0 0 0 1 0 0 0 1,1 2 1000,0.25", "R", "field 'R': rotation has det -1"),
        (f"2,3,5,0.5,{R0},1 2 nan,0.25", "t", "field 't' has a non-finite value"),
        (f"2,3,5,0.5,{R0},1 2,0.25", "t", "field 't' must hold 3"),
        (f"2,3,5,0.5,{R0},1 2 1000,-2", "time", "field 'time' must be >= 0 s or -1"),
    ],
)
def test_malformed_line_names_line_and_field(tmp_path, bad, field, message):
    with pytest.raises(ResultsFormatError, match=f"line 4: {message}") as info:
        _read(tmp_path, GOOD, GOOD.replace(",5,", ",6,"), bad, GOOD.replace(",5,", ",7,"))
    assert info.value.line == 4 and info.value.field == field
    assert "r.csv" in str(info.value)


def test_header_is_required(tmp_path):
    with pytest.raises(ResultsFormatError, match="line 1 must be the header") as info:
        _read(tmp_path, GOOD, header=None)
    assert info.value.field == "header"
    with pytest.raises(ResultsFormatError, match="line 1 must be the header"):
        _read(tmp_path, header=None)
    with pytest.raises(FileNotFoundError, match=r"missing\.csv"):
        read_results_csv(tmp_path / "missing.csv")


def test_time_must_agree_within_an_image_and_nothing_is_returned(tmp_path):
    with pytest.raises(
        ResultsFormatError, match=r"line 3: field 'time' is 0\.3 but line 2 gives 0\.25"
    ) as info:
        _read(tmp_path, GOOD, GOOD.replace(",5,", ",6,").replace(",0.25", ",0.3"))
    assert info.value.field == "time"
    # other images may have other times
    assert len(_read(tmp_path, GOOD, GOOD.replace("2,3,", "2,4,").replace(",0.25", ",0.3"))) == 2


def test_error_on_the_last_line_still_rejects_the_file(tmp_path):
    lines = [GOOD.replace(",5,", f",{k},") for k in range(50)] + ["2,3,5,0.5,1 0 0,1 2 3,0.25"]
    with pytest.raises(ResultsFormatError, match="line 52"):
        _read(tmp_path, *lines)


def test_check_rotation_tolerance():
    R = Rotation.random(random_state=3).as_matrix()
    check_rotation(np.round(R, 6))  # 6 decimals, as often written
    with pytest.raises(InvalidRotationError, match="shape"):
        check_rotation(np.eye(4))
    with pytest.raises(InvalidRotationError, match="not orthonormal"):
        check_rotation(R * 1.01)


def test_reads_the_lmo_reference_results(lmo_dir):
    ests = read_results_csv(lmo_dir / "reference_results_dev.csv")
    assert len(ests) == 280
    assert all(e.time == -1 for e in ests)
    assert len({(e.scene_id, e.im_id, e.obj_id) for e in ests}) == 280
