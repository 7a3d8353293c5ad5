"""bench/gpu.sh in its reduced CPU mode (what CI can run): every step runs and every figure lands as
JSON in $OUT, with the card's name (here: none), the model figures and the service benchmark's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.service_report import BEGIN, END

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_gpu_sh_runs_in_its_reduced_cpu_mode_and_writes_every_figure(tmp_path):
    out = tmp_path / "bench-out"
    env = {**os.environ, "OUT": str(out), "PVIT6D_BENCH_CPU": "1"}
    t0 = time.monotonic()
    proc = subprocess.run(["bash", str(REPO / "bench" / "gpu.sh")], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    seconds = time.monotonic() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    card = json.loads((out / "card.json").read_text())
    assert card["mode"] == "cpu" and card["card"] == "none (CPU reduced mode)" and card["cores"] >= 1
    model = json.loads((out / "model.json").read_text())
    assert model["device"] == "cpu" and {r["dtype"] for r in model["inference"]} == {"fp32", "bf16"}
    assert all(r["ours_rois_s"] > 0 for r in model["inference"])
    service = json.loads((out / "service.json").read_text())
    assert service["machine"]["device"] == "cpu"
    assert set(service["capacity"]) == {"service_rest", "service_grpc", "litserve"}
    assert all(v > 0 for v in service["capacity"].values()) and service["ceiling_rois_per_s"] > 0
    assert {"service_rest_vs_engine", "service_rest_vs_litserve", "service_rest_batching_on_vs_off",
            "p99_service_rest_over_litserve"} <= set(service["ratios"])
    assert len(service["load_avg_start"]) == 3 and len(service["load_avg_end"]) == 3
    views = json.loads((out / "crop_views.json").read_text())
    assert views["device"] == "cpu" and [r["views"] for r in views["rows"]] == [1, 3, 5, 9]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["card"] == card["card"] and summary["model_rois_per_s"]
    assert len(summary["crop_views_ms"]) == 4 and all(v > 0 for v in summary["crop_views_ms"].values())
    assert summary["service_capacity_rois_per_s"] == service["capacity"]
    assert seconds < 480  # the GPU run must finish in under 8 minutes; the reduced one well within it

    # the report of that run: its BENCHMARKS.md section and plots, rebuilt from service.json alone
    md, plots = tmp_path / "BENCHMARKS.md", tmp_path / "plots"
    md.write_text(f"# before\n{BEGIN}\nold\n{END}\n# after\n")
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "service.py"), "--from-json",
                           str(out / "service.json"), "--write-md", str(md), "--plots-dir", str(plots)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    text = md.read_text()
    assert text.startswith("# before\n") and text.endswith("# after\n") and "\nold\n" not in text
    ratio = service["ratios"]["service_rest_vs_engine"]
    met = service["targets_met"]["service >= 0.9x engine only (REST)"]
    assert f"| {ratio:.2f} | >= 0.9 | {'yes' if met else '**no**'} |" in text
    assert (plots / "service_throughput.png").stat().st_size > 0 and (plots / "service_latency_cdf.png").is_file()
    assert "![service_latency_cdf](plots/service_latency_cdf.png)" in text
