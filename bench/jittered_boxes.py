"""Write a BOP22 detections file of a test split's visible boxes, jittered like a loose detector's.

    python -m bench.jittered_boxes DATASET_DIR OUT.json --noise 0.05 [--seed 0]
    pvit6d evaluate DATASET_DIR --detections OUT.json [--no-box-fit]

Each target instance's bbox_visib (x, y, w, h) becomes a box whose centre moves by N(0, noise * w) and
N(0, noise * h) and whose width and height are scaled by exp(N(0, noise)), independently. With it the
box fit (pvit6d/geometry/box_fit.py) is measured on boxes less tight than the ground truth's.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pvit6d.data.bop import load_targets
from pvit6d.evaluation.evaluate import gt_detections, target_images
from pvit6d.evaluation.scoring import load_ground_truth


def jittered_detections(dataset_dir: Path, noise: float, seed: int, split: str = "test") -> list[dict]:
    """BOP22 detection entries, one per default box of `pvit6d evaluate` (evaluate.gt_detections), score 1."""
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    rng = np.random.default_rng(seed)
    targets = load_targets(dataset_dir)
    scenes = load_ground_truth(dataset_dir, targets, split)
    out = []
    for (scene_id, im_id), obj_ids in sorted(target_images(targets).items()):
        for det in gt_detections(scenes[scene_id], im_id, obj_ids):
            x, y, w, h = det.bbox
            cx = x + w / 2 + rng.normal(0.0, noise * w)
            cy = y + h / 2 + rng.normal(0.0, noise * h)
            w2, h2 = w * float(np.exp(rng.normal(0.0, noise))), h * float(np.exp(rng.normal(0.0, noise)))
            out.append({"scene_id": scene_id, "image_id": im_id, "category_id": det.obj_id,
                        "bbox": [cx - w2 / 2, cy - h2 / 2, w2, h2], "score": 1.0, "time": -1.0})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.jittered_boxes", description=__doc__.splitlines()[0])
    p.add_argument("dataset_dir", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--noise", type=float, default=0.05, help="relative jitter (fraction of the box size)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    dets = jittered_detections(args.dataset_dir, args.noise, args.seed)
    args.out.write_text(json.dumps(dets) + "\n")
    print(f"{len(dets)} detections written to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
