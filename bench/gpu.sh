#!/usr/bin/env bash
# One prepared benchmark run for a GPU machine, under 8 minutes:
#   1. the card (nvidia-smi: name, memory, driver) and the software versions;
#   2. model RoIs/s for variants s and b, fp32 and bf16, batch 1/8/32/128 (bench/model.py);
#   3. the service benchmark on CUDA (bench/service.py: engine only, service REST/gRPC, batching off,
#      LitServe), with the bundled default model, or a random-weight variant s without one;
#   4. what test-time crop views cost with the bundled model: 32 detections at 1/3/5/7 views
#      (bench/crop_views.py).
# Every figure is written as JSON into $OUT (default ./bench-out): card.json, model.json, service.json,
# crop_views.json, summary.json (the card's name beside the headline figures).
#
# Without a usable GPU (or with PVIT6D_BENCH_CPU=1) it runs a reduced mode on the CPU (tiny sizes,
# ~2 min) writing the same files, so that the script itself is tested (tests/bench/test_gpu_sh.py).
#
#   bash bench/gpu.sh                   # on the GPU machine
#   OUT=/tmp/b PVIT6D_BENCH_CPU=1 bash bench/gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-./bench-out}"
mkdir -p "$OUT"
if [ -n "${PYTHON:-}" ]; then PY="$PYTHON"; elif [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

mode=cpu
if [ "${PVIT6D_BENCH_CPU:-0}" != 1 ] && command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 \
    && "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)'; then
  mode=gpu
fi
echo "bench/gpu.sh: mode $mode, writing to $OUT"
start=$(date +%s)

# 1. the card and the software
if [ "$mode" = gpu ]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/nvidia-smi.csv"
else
  : > "$OUT/nvidia-smi.csv"
fi
"$PY" - "$OUT" "$mode" <<'EOF'
import json, os, platform, sys
import torch
out, mode = sys.argv[1], sys.argv[2]
rows = [r.split(", ") for r in open(os.path.join(out, "nvidia-smi.csv")).read().splitlines() if r.strip()]
cards = [{"name": r[0], "memory": r[1], "driver": r[2]} for r in rows if len(r) >= 3]
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "unknown")
info = {"mode": mode, "card": cards[0]["name"] if cards else "none (CPU reduced mode)", "cards": cards,
        "cpu": cpu, "cores": len(os.sched_getaffinity(0)), "torch": torch.__version__,
        "cuda": torch.version.cuda, "python": platform.python_version()}
json.dump(info, open(os.path.join(out, "card.json"), "w"), indent=1)
print("card:", info["card"])
EOF

# 2. the model benchmark
if [ "$mode" = gpu ]; then
  timeout 240 "$PY" bench/model.py --device cuda --variants s,b --batches 1,8,32,128 --repeats 3 --no-train \
    --precisions fp32,bf16 --json "$OUT/model.json"
else
  timeout 300 "$PY" bench/model.py --device cpu --quick --no-train --precisions fp32,bf16 --json "$OUT/model.json"
fi

# 3. the service benchmark
if [ "$mode" = gpu ]; then
  timeout 300 "$PY" bench/service.py --device cuda --random-variant s --level-s 4 --warmup-s 1 --engine-s 2 \
    --json "$OUT/service.json"
else
  timeout 300 "$PY" bench/service.py --device cpu --quick --json "$OUT/service.json"
fi

# 4. the cost of test-time crop views
if [ "$mode" = gpu ]; then
  timeout 120 "$PY" bench/crop_views.py --device cuda --repeats 10 --json "$OUT/crop_views.json"
else
  timeout 120 "$PY" bench/crop_views.py --device cpu --rois 4 --repeats 1 --json "$OUT/crop_views.json"
fi

# 5. the summary: the card's name beside the headline figures
"$PY" - "$OUT" "$(( $(date +%s) - start ))" <<'EOF'
import json, os, sys
out, seconds = sys.argv[1], int(sys.argv[2])
card = json.load(open(os.path.join(out, "card.json")))
model = json.load(open(os.path.join(out, "model.json")))
service = json.load(open(os.path.join(out, "service.json")))
views = json.load(open(os.path.join(out, "crop_views.json")))
rows = model.get("inference", [])
summary = {
    "card": card["card"], "mode": card["mode"], "seconds": seconds,
    "model_rois_per_s": {f"{r['variant']} {r['dtype']} batch {r['batch']}": round(r["ours_rois_s"], 1) for r in rows},
    "service_capacity_rois_per_s": service["capacity"], "engine_only_rois_per_s": service["engine"]["rois_per_s"],
    "service_ratios": service["ratios"], "service_targets_met": service["targets_met"],
    "service_model": service["model"],
    "crop_views_ms": {f"{r['views']} views, {views['rois']} detections": r["ms"] for r in views["rows"]},
}
json.dump(summary, open(os.path.join(out, "summary.json"), "w"), indent=1)
print(json.dumps(summary, indent=1))
EOF
echo "bench/gpu.sh: done in $(( $(date +%s) - start )) s; figures in $OUT"
