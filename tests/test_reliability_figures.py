"""RELIABILITY.md's rendering (tests/reliability/figures.py), not a reliability check itself: runs by default."""

from __future__ import annotations

from tests.reliability.figures import ROWS, render


def figure(measured: str, passed: bool = True) -> dict:
    return {"measured": measured, "passed": passed, "numbers": {}, "quick": False, "when": "2026-01-02T03:04:05+00:00",
            "load_avg": 1.5}


def test_rows_missing_from_the_figures_file_are_kept_from_the_earlier_file_only_when_asked():
    first, second = list(ROWS)[:2]
    earlier = render({"figures": {first: figure("old numbers"), second: figure("old too")}, "machine": {}})
    data = {"figures": {second: figure("new numbers", passed=False)}, "machine": {}}
    plain = render(data)
    kept = render(data, earlier)
    assert f"| {ROWS[first][0]} | {ROWS[first][1]} | not run | - | - |" in plain
    assert f"| {ROWS[first][0]} | {ROWS[first][1]} | old numbers | pass (earlier run) | 1.5 |" in kept
    assert "new numbers | **FAIL** |" in kept and "old too" not in kept
    assert "Rows marked *earlier run* (1)" in kept and "earlier run" not in plain
    assert render(data, kept).count("(earlier run) (earlier run)") == 0  # kept twice, marked once
