"""`pvit6d evaluate DATASET_DIR`: predict every target of a BOP test split and score the poses.

Boxes come from the ground truth (bbox_visib of each instance of a target object) unless a BOP22
detections file is given. Poses go to a BOP19 results CSV (score = the predicted confidence of the
detected class, time = measured seconds per image), are scored like `pvit6d eval-results`, and the
confidence analysis is added (Spearman rho between confidence and GT 3D IoU, recall as a function of
the confidence threshold per object, a scatter plot), and so is the error breakdown (lateral, depth
and rotation errors; the recall with the GT translation or the GT rotation put in).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pvit6d.calibration import CalibrationSet, check_calibration
from pvit6d.data.bop import load_targets
from pvit6d.data.detections import load_bop22_detections
from pvit6d.data.results import write_results_csv
from pvit6d.evaluation.confidence_analysis import (
    ConfidencePoint,
    plot_confidence_vs_iou,
    plot_recall_vs_threshold,
    recall_vs_threshold,
    spearman,
)
from pvit6d.evaluation.error_breakdown import format_breakdown, pose_errors, summarize
from pvit6d.evaluation.scoring import Report, TargetResult, load_ground_truth, score_estimates
from pvit6d.geometry.box3d import pose_box_iou
from pvit6d.geometry.box_fit import DEFAULT_BOX_FIT, BoxFit
from pvit6d.geometry.crop_views import SINGLE_VIEW, VIEW_COUNTS, CropViews
from pvit6d.inference import Detection, PoseEstimator
from pvit6d.objects import ObjectInfo, ObjectRegistry


def symmetric_iou(obj: ObjectInfo, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
    """3D IoU against the symmetric copy of the GT pose closest in rotation to the estimate."""
    if obj.symmetric:
        Rs = R_gt @ obj.sym_R  # (S, 3, 3)
        s = int(np.argmax(np.einsum("ij,sij->s", R_est, Rs)))  # max trace of R_est^T R = min angle
        R_gt, t_gt = Rs[s], R_gt @ obj.sym_t[s] + t_gt
    return pose_box_iou(R_est, t_est, R_gt, t_gt, obj.box_min, obj.extent)


def target_images(targets: Sequence[Any]) -> dict[tuple[int, int], set[int]]:
    """{(scene_id, im_id): the obj_ids targeted in that image} of a split's targets."""
    images: dict[tuple[int, int], set[int]] = {}
    for t in targets:
        images.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
    return images


def gt_detections(scene: Any, im_id: int, obj_ids: set[int]) -> list[Detection]:
    """The default boxes: bbox_visib of every GT instance of `obj_ids` in the image, if not empty."""
    dets = []
    for gt, info in zip(scene.gt[im_id], scene.gt_info[im_id], strict=True):
        if gt.obj_id in obj_ids and info.bbox_visib[2] > 0 and info.bbox_visib[3] > 0:
            dets.append(Detection(gt.obj_id, tuple(float(v) for v in info.bbox_visib)))
    return dets


def predict_split(
    estimator: PoseEstimator, dataset_dir: Path, targets: Sequence[Any], scenes: dict[int, Any],
    detections: dict[tuple[int, int], list[Any]] | None = None, progress: bool = False,
) -> list[dict[str, Any]]:
    """One BOP19 result row per pose (scene_id, im_id, obj_id, score, R, t, time)."""
    images = target_images(targets)
    keys = sorted(images)
    if progress:
        from tqdm import tqdm

        keys = tqdm(keys, desc="images", file=sys.stderr)
    rows: list[dict[str, Any]] = []
    for scene_id, im_id in keys:
        scene = scenes[scene_id]
        obj_ids = images[(scene_id, im_id)]
        if detections is None:
            dets = gt_detections(scene, im_id, obj_ids)
        else:
            dets = [Detection(d.obj_id, tuple(float(v) for v in d.bbox), d.score)
                    for d in detections.get((scene_id, im_id), []) if d.obj_id in obj_ids]
        t0 = time.perf_counter()
        bgr = cv2.imread(str(scene.rgb_path(im_id)), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OSError(f"cannot read image {scene.rgb_path(im_id)}")
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        poses, _ = estimator.estimate(image, scene.cameras[im_id].K, dets)
        elapsed = time.perf_counter() - t0
        for p in poses:  # refined_obj_id and confidence: the class and score the service judges (calibration)
            rows.append({"scene_id": scene_id, "im_id": im_id, "obj_id": p.detected_obj_id,
                         "score": p.detected_confidence, "R": p.R, "t": p.t, "time": elapsed,
                         "refined_obj_id": p.obj_id, "confidence": p.confidence})
    return rows


def matched_estimates(report: Report, rows: Sequence[dict[str, Any]],
                      scenes: dict[int, Any]) -> Iterator[tuple[TargetResult, dict[str, Any], Any]]:
    """(target result, its assigned estimate row, the GT instance it was scored against), per target with one."""
    for r in report.targets:
        if r.est_index is not None:
            yield r, rows[r.est_index], scenes[r.scene_id].gt[r.im_id][r.gt_index]


def confidence_points(report: Report, rows: Sequence[dict[str, Any]], scenes: dict[int, Any],
                      registry: ObjectRegistry) -> list[ConfidencePoint]:
    return [ConfidencePoint(r.obj_id, float(est["score"]),
                            symmetric_iou(registry[r.obj_id], est["R"], est["t"], gt.R, gt.t), r.success)
            for r, est, gt in matched_estimates(report, rows, scenes)]


def error_breakdown(report: Report, rows: Sequence[dict[str, Any]], scenes: dict[int, Any],
                    registry: ObjectRegistry) -> dict[str, Any]:
    """`error_breakdown.summarize` of every target's assigned estimate against its GT instance."""
    errors = [pose_errors(registry[r.obj_id], est["R"], est["t"], gt.R, gt.t,
                          scenes[r.scene_id].gt_info[r.im_id][r.gt_index].visib_fract)
              for r, est, gt in matched_estimates(report, rows, scenes)]
    return summarize(errors, {o.obj_id: o.n_targets for o in report.per_object.values()})


@dataclass(frozen=True)
class ScoredSplit:
    """A split's poses (BOP19 rows) scored against its ground truth."""

    report: Report
    rows: list[dict[str, Any]]
    scenes: dict[int, Any]
    registry: ObjectRegistry


def predict_and_score(estimator: PoseEstimator, dataset_dir: Path, detections_file: str | Path | None = None,
                      split: str = "test", progress: bool = False) -> ScoredSplit:
    """Predict every target of a BOP split (GT visible boxes, or a detections file) and score the poses."""
    targets = load_targets(dataset_dir)
    scenes = load_ground_truth(dataset_dir, targets, split)
    registry = ObjectRegistry.from_models_dir(dataset_dir / "models")
    detections = load_bop22_detections(detections_file) if detections_file else None
    rows = predict_split(estimator, dataset_dir, targets, scenes, detections, progress)
    return ScoredSplit(score_estimates(rows, targets, scenes, registry), rows, scenes, registry)


Pose = tuple[int, float, bool]  # (obj_id the service judges it as, its confidence, ADD(-S) correct)


def split_poses(scored: ScoredSplit) -> tuple[list[Pose], dict[int, int]]:
    """Every scored target's pose as (refined obj_id, refined confidence, ADD(-S) correct); targets per object."""
    poses = [(int(row["refined_obj_id"]), float(row["confidence"]), bool(r.success))
             for r in scored.report.targets if r.est_index is not None for row in [scored.rows[r.est_index]]]
    return poses, {o.obj_id: o.n_targets for o in scored.report.per_object.values()}


def calibration_check(calibrations: CalibrationSet, scored: ScoredSplit) -> dict[str, Any]:
    """Per stored precision and object: the model's thresholds applied to this split's poses (JSON-ready)."""
    poses, targets = split_poses(scored)
    out: dict[str, Any] = {}
    for precision in calibrations.precisions:
        checks = check_calibration(calibrations.get(precision), poses, targets)
        out[f"{precision:g}"] = {str(obj_id): {
            "threshold": c.threshold, "promised": c.promised, "calibrated_precision": c.calibrated_precision,
            "precision": c.precision, "recall": round(c.recall, 4), "accepted": c.accepted, "correct": c.correct,
            "poses": c.poses, "targets": c.targets} for obj_id, c in checks.items()}
        accepted = sum(c.accepted for c in checks.values())
        correct = sum(c.correct for c in checks.values())
        out[f"{precision:g}"]["all"] = {"precision": correct / accepted if accepted else None, "accepted": accepted,
                                       "correct": correct, "recall": round(correct / max(sum(targets.values()), 1), 4),
                                       "targets": sum(targets.values())}
    return out


def evaluate(
    dataset_dir: str | Path, checkpoint: str | Path | None = None, detections_file: str | Path | None = None,
    out_dir: str | Path | None = None, device: str = "auto", precision: str = "auto", split: str = "test",
    progress: bool = False, box_fit: BoxFit | None = DEFAULT_BOX_FIT, views: CropViews = SINGLE_VIEW,
) -> dict[str, Any]:
    """Predict, write results and plots (if out_dir), return the metrics dict (eval-results keys + rho)."""
    dataset_dir = Path(dataset_dir)
    estimator = PoseEstimator.from_checkpoint(checkpoint, device=device, precision=precision, box_fit=box_fit,
                                              views=views)
    scored = predict_and_score(estimator, dataset_dir, detections_file, split, progress)
    report, rows, scenes, registry = scored.report, scored.rows, scored.scenes, scored.registry
    points = confidence_points(report, rows, scenes, registry)
    result = report.to_json()
    rho = spearman(points)
    rho_high = spearman(points, min_confidence=0.5)
    result["spearman_rho"] = None if rho is None else round(rho, 3)
    result["spearman_rho_conf_gt_0_5"] = None if rho_high is None else round(rho_high, 3)
    for obj_id, entry in result["per_object"].items():
        r = spearman([p for p in points if p.obj_id == int(obj_id)])
        entry["spearman_rho"] = None if r is None else round(r, 3)
    times = sorted({(row["scene_id"], row["im_id"]): row["time"] for row in rows}.values())
    result["seconds_per_image"] = round(float(np.mean(times)), 4) if times else None
    result["error_breakdown"] = error_breakdown(report, rows, scenes, registry)
    result["model"] = estimator.model_info
    if estimator.calibration is not None:  # the stored thresholds against this split's poses
        result["calibration_check"] = calibration_check(estimator.calibration, scored)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_results_csv(out / f"pvit6d_{dataset_dir.name}-{split}.csv", rows)
        n_targets = {o.obj_id: o.n_targets for o in report.per_object.values()}
        plot_recall_vs_threshold(recall_vs_threshold(points, n_targets), out / "recall_vs_confidence.png")
        plot_confidence_vs_iou(points, out / "confidence_vs_iou.png", rho)
        (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    result["_report"] = report
    return result


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset_dir", help="BOP dataset folder (test_targets_bop19.json, test/, models/)")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled default model)")
    p.add_argument("--detections", default=None, help="BOP22 detections JSON (default: GT visible boxes)")
    p.add_argument("--out", default=None, help="folder for the results CSV, plots and metrics.json")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    p.add_argument("--split", default="test")
    p.add_argument("--no-box-fit", action="store_true",
                   help="keep the network's translation (no fit of the projected object to its box)")
    p.add_argument("--views", type=int, default=1, choices=VIEW_COUNTS,
                   help="test-time crop views per detection whose poses are combined: 3 adds two crops turned "
                        "by +-15 degrees, 5 two scaled by 1 +- 0.1, 9 four shifted by 0.1 (default 1)")


def run_evaluate(args: argparse.Namespace) -> int:
    result = evaluate(args.dataset_dir, args.checkpoint, args.detections, args.out, args.device, args.precision,
                      args.split, progress=not args.json, box_fit=None if args.no_box_fit else DEFAULT_BOX_FIT,
                      views=CropViews(args.views))
    report: Report = result.pop("_report")
    if args.json:
        print(json.dumps(result))
    else:
        print(report.format_table())
        print(f"Spearman rho (confidence vs 3D IoU): all {result['spearman_rho']}, "
              f"confidence > 0.5: {result['spearman_rho_conf_gt_0_5']}")
        print("Error breakdown (medians; ADD(-S) recall with the GT translation or the GT rotation put in):")
        print(format_breakdown(result["error_breakdown"]))
        print(f"seconds per image: {result['seconds_per_image']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pvit6d evaluate")
    add_evaluate_arguments(p)
    return run_evaluate(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
