"""bench/crop_views.py runs and reports one row per view count, timed against one view."""

from __future__ import annotations

import json

from bench.crop_views import main
from pvit6d.geometry.crop_views import VIEW_COUNTS


def test_the_views_bench_reports_every_count(tmp_path, capsys):
    out = tmp_path / "views.json"
    assert main(["--rois", "2", "--repeats", "1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["views"] for r in rows] == list(VIEW_COUNTS)
    assert rows[0]["x_one_view"] == 1.0 and all(r["ms"] > 0 for r in rows)
    assert "| 9 |" in capsys.readouterr().out
