"""What test-time crop views cost: `PoseEstimator.prepare` + `predict` of one image's detections, per view count.

The bundled model on the CPU (or --device), the box fit on as in the service; each view count is timed
against one view in the same run, the counts interleaved repeat by repeat, best of --repeats. The accuracy
side of the trade is `pvit6d evaluate DATASET --views N` (TRAINING.md, "Test-time crop views").

    python bench/crop_views.py                  # about a minute on 2 cores
    python bench/crop_views.py --rois 8 --threads 2 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # `python bench/crop_views.py` from anywhere
    sys.path.insert(0, str(REPO))

from pvit6d.geometry.crop_views import VIEW_COUNTS  # noqa: E402
from pvit6d.inference import Detection, PoseEstimator  # noqa: E402

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])  # LM-O's camera


def detections(estimator: PoseEstimator, n: int, seed: int = 0) -> list[Detection]:
    """n boxes of 40-120 px inside a 640x480 image, objects in turn."""
    rng = np.random.default_rng(seed)
    ids = estimator.objects.ids
    out = []
    for i in range(n):
        w, h = rng.uniform(40, 120, 2)
        x, y = rng.uniform(0, 640 - w), rng.uniform(0, 480 - h)
        out.append(Detection(ids[i % len(ids)], (float(x), float(y), float(w), float(h))))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rois", type=int, default=32, help="detections in the image (default 32)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    image = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    est = PoseEstimator.from_checkpoint(None, device=args.device, precision="fp32")
    dets = detections(est, args.rois)
    best = {n: float("inf") for n in VIEW_COUNTS}
    for n in VIEW_COUNTS:  # warm-up
        est.estimate(image, K, dets, views=n)
    for _ in range(args.repeats):
        for n in VIEW_COUNTS:  # each request chooses its views, as a service client's does
            t0 = time.perf_counter()
            est.estimate(image, K, dets, views=n)
            best[n] = min(best[n], time.perf_counter() - t0)
    rows = [{"views": n, "ms": round(1000 * best[n], 1), "x_one_view": round(best[n] / best[1], 2)}
            for n in VIEW_COUNTS]
    print(f"prepare + predict of {args.rois} detections, {args.device}, {args.threads} thread(s), "
          f"best of {args.repeats}")
    print("| views | ms | x one view |\n|---|---|---|")
    for r in rows:
        print(f"| {r['views']} | {r['ms']} | {r['x_one_view']} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"rois": args.rois, "device": args.device,
                                               "threads": args.threads, "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
