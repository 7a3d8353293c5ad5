"""Score pose estimates against a BOP test split: ADD(-S) recall at 0.1 d and AUC, per object.

Conventions (those of the BOP toolkit's add/adi evaluation; DESIGN.md section 3):
- targets from DATASET_DIR/test_targets_bop19.json, ground truth from DATASET_DIR/test/,
  meshes from DATASET_DIR/models/ (ADD/ADD-S on the mesh vertices, diameters from models_info;
  the resampled models_eval/ meshes give different figures: 43.10 / 67.44 instead of the
  reference 43.20 / 67.58 on the LM-O slice);
- ADD-S for objects with symmetries in models_info.json, ADD otherwise;
- per target (scene, image, object, inst_count n): the n highest-scoring estimates of that object
  in that image are matched greedily, in decreasing score, each to the not yet matched GT
  instance with the smallest error below the threshold (the toolkit's `match_poses`); with n = 1
  this is "the highest-scoring estimate, correct if its error < 0.1 d";
- a target without an estimate is a failure; estimates for non-target objects are ignored;
- recall: matched GT instances / targets, per object (threshold error < 0.1 diameter);
- AUC: accuracy (error <= threshold) on thresholds 0..100 mm in 0.1 mm steps, trapezoid rule,
  per object; the means are over objects.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pvit6d.data.bop import TARGETS_BOP19, BopScene, Target, load_scene, load_targets
from pvit6d.data.results import ResultRow, read_results_csv
from pvit6d.metrics import (
    RECALL_DIAMETER_FRACTION,
    add_or_adds_error,
    auc_thresholds,
    curve_auc_percent,
)
from pvit6d.objects import ObjectRegistry

VISIB_GT_MIN = 0.1
"""Only used to pick GT instances when an image holds more instances than the target counts."""


class ScoringError(ValueError):
    """Targets, ground truth and models that do not fit together."""


@dataclass(frozen=True)
class TargetResult:
    """Outcome for one GT instance that is a target.

    error: ADD(-S) in mm of the estimate assigned to it (inf without one); success: matched at the
    recall threshold (error < threshold = 0.1 d). est_index: position of that estimate in the scored
    sequence (None without one), score its score. For n = 1 targets success == error < threshold;
    with several instances, an unmatched instance gets the best remaining estimate (greedy, no
    threshold) for `error`.
    """

    scene_id: int
    im_id: int
    obj_id: int
    gt_index: int
    est_index: int | None
    score: float | None
    error: float
    threshold: float
    success: bool


@dataclass(frozen=True)
class ObjectScore:
    """Per-object figures in percent (unrounded)."""

    obj_id: int
    n_targets: int
    symmetric: bool
    add_s_recall: float
    auc_add_s: float


@dataclass(frozen=True)
class Report:
    """Scores of one set of estimates; percentages unrounded (see `to_json`)."""

    n_targets: int
    mean_add_s_recall: float
    mean_auc_add_s: float
    per_object: Mapping[int, ObjectScore]
    targets: tuple[TargetResult, ...]

    def to_json(self) -> dict[str, Any]:
        """The eval-results JSON, percentages rounded to 2 decimals.

        {"n_targets", "mean_add_s_recall", "mean_auc_add_s", "per_object": {"<obj_id>": {...}}}
        """
        return {
            "n_targets": self.n_targets,
            "mean_add_s_recall": round(self.mean_add_s_recall, 2),
            "mean_auc_add_s": round(self.mean_auc_add_s, 2),
            "per_object": {
                str(o.obj_id): {"add_s_recall": round(o.add_s_recall, 2), "auc_add_s": round(o.auc_add_s, 2)}
                for o in self.per_object.values()
            },
        }

    def format_table(self) -> str:
        """Human-readable per-object table with the means."""
        rows = [f"{'obj':>5} {'metric':>6} {'targets':>7} {'ADD(-S)@0.1d %':>14} {'AUC %':>7}"]
        for o in self.per_object.values():
            metric = "ADD-S" if o.symmetric else "ADD"
            rows.append(
                f"{o.obj_id:>5} {metric:>6} {o.n_targets:>7} {o.add_s_recall:>14.2f} {o.auc_add_s:>7.2f}"
            )
        rows.append(
            f"{'mean':>5} {'':>6} {self.n_targets:>7} {self.mean_add_s_recall:>14.2f} "
            f"{self.mean_auc_add_s:>7.2f}"
        )
        return "\n".join(rows)


def greedy_match(errors: np.ndarray, threshold: float, inclusive: bool = False) -> list[int]:
    """Toolkit matching: errors (E, G) with estimates in decreasing score order.

    Each estimate in turn takes the unmatched GT with the smallest error below the threshold
    (`error < threshold`, or `<=` when inclusive); ties go to the lower GT index. Returns per
    estimate the matched GT column or -1.
    """
    matched: list[int] = []
    taken: set[int] = set()
    for row in errors:
        best, best_err = -1, math.inf
        for g, e in enumerate(row):
            ok = e <= threshold if inclusive else e < threshold
            if ok and g not in taken and e < best_err:
                best, best_err = g, e
        matched.append(best)
        if best >= 0:
            taken.add(best)
    return matched


def _target_gt_indices(target: Target, scene: BopScene) -> list[int]:
    if target.im_id not in scene.gt:
        raise ScoringError(f"target {target}: image {target.im_id} has no ground truth in {scene.path}")
    gts = [k for k, g in enumerate(scene.gt[target.im_id]) if g.obj_id == target.obj_id]
    if len(gts) > target.inst_count and scene.gt_info is not None:
        infos = scene.gt_info[target.im_id]
        gts = [k for k in gts if infos[k].visib_fract >= VISIB_GT_MIN]
    if len(gts) != target.inst_count:
        raise ScoringError(
            f"target {target}: expected {target.inst_count} GT instance(s) of object {target.obj_id} "
            f"in scene {target.scene_id} image {target.im_id}, found {len(gts)}"
        )
    return gts


def _as_estimates(estimates: Sequence[ResultRow | Mapping[str, Any]]) -> list[ResultRow]:
    return [
        e if isinstance(e, ResultRow) else ResultRow.from_mapping(e, f"estimate {k}")
        for k, e in enumerate(estimates)
    ]


def score_estimates(
    estimates: Sequence[ResultRow | Mapping[str, Any]],
    targets: Sequence[Target],
    scenes: Mapping[int, BopScene],
    registry: ObjectRegistry,
) -> Report:
    """Score in-memory estimates (ResultRow or dicts with scene_id, im_id, obj_id, score, R, t).

    scenes: {scene_id: BopScene} holding the GT of every target image; registry: objects with
    `vertices` loaded (ObjectRegistry.from_models_dir). Returns the Report with per-target results.
    """
    ests = _as_estimates(estimates)
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for k, e in enumerate(ests):
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(k)

    thresholds = auc_thresholds()
    results: list[TargetResult] = []
    single_errors: dict[int, list[float]] = {}  # per object: errors of n = 1 targets
    curve_counts: dict[int, np.ndarray] = {}  # per object: matched counts of n > 1 targets per threshold
    for target in targets:
        if target.scene_id not in scenes:
            raise ScoringError(f"target {target}: no ground truth loaded for scene {target.scene_id}")
        scene = scenes[target.scene_id]
        if target.obj_id not in registry:
            raise ScoringError(
                f"target {target}: object {target.obj_id} is not among the models {list(registry.ids)}"
            )
        obj = registry[target.obj_id]
        if obj.vertices is None:
            raise ScoringError(
                f"object {obj.obj_id} has no mesh vertices loaded; load the registry with meshes"
            )
        gts = _target_gt_indices(target, scene)
        candidates = by_key.get((target.scene_id, target.im_id, target.obj_id), [])
        # Stable sort: equal scores keep file order, as Python's sorted(reverse=True) in the toolkit.
        top = sorted(candidates, key=lambda k: -ests[k].score)[: target.inst_count]
        gt_list = scene.gt[target.im_id]
        errors = np.array(
            [
                [
                    add_or_adds_error(
                        ests[k].R, ests[k].t, gt_list[g].R, gt_list[g].t, obj.vertices, obj.symmetric
                    )
                    for g in gts
                ]
                for k in top
            ],
            dtype=np.float64,
        ).reshape(len(top), len(gts))
        threshold = RECALL_DIAMETER_FRACTION * obj.diameter
        results.extend(_target_results(target, gts, top, ests, errors, threshold))
        if target.inst_count == 1:
            single_errors.setdefault(obj.obj_id, []).append(float(errors[0, 0]) if len(top) else math.inf)
        else:
            counts = curve_counts.setdefault(obj.obj_id, np.zeros(len(thresholds)))
            counts += _matched_counts(errors, thresholds)

    per_object: dict[int, ObjectScore] = {}
    for obj_id in sorted({t.obj_id for t in targets}):
        obj_results = [r for r in results if r.obj_id == obj_id]
        n = len(obj_results)
        matched = np.zeros(len(thresholds))
        errs = np.sort(np.asarray(single_errors.get(obj_id, []), dtype=np.float64))
        matched += np.searchsorted(errs, thresholds, side="right")
        matched += curve_counts.get(obj_id, 0.0)
        per_object[obj_id] = ObjectScore(
            obj_id=obj_id,
            n_targets=n,
            symmetric=registry[obj_id].symmetric,
            add_s_recall=100.0 * sum(r.success for r in obj_results) / n,
            auc_add_s=curve_auc_percent(matched / n, thresholds),
        )
    if not per_object:
        raise ScoringError("no targets to score")
    return Report(
        n_targets=len(results),
        mean_add_s_recall=float(np.mean([o.add_s_recall for o in per_object.values()])),
        mean_auc_add_s=float(np.mean([o.auc_add_s for o in per_object.values()])),
        per_object=per_object,
        targets=tuple(results),
    )


def _target_results(
    target: Target,
    gts: list[int],
    top: list[int],
    ests: list[ResultRow],
    errors: np.ndarray,
    threshold: float,
) -> list[TargetResult]:
    """Per-GT outcome: matches at the recall threshold, then leftovers assigned without threshold."""
    match = greedy_match(errors, threshold) if len(top) else []
    assigned: dict[int, int] = {g: e for e, g in enumerate(match) if g >= 0}
    success = set(assigned)
    free_rows = [e for e, g in enumerate(match) if g < 0]
    free_cols = [g for g in range(len(gts)) if g not in assigned]
    if free_rows and free_cols:
        rest = greedy_match(errors[np.ix_(free_rows, free_cols)], math.inf)
        for r, c in enumerate(rest):
            if c >= 0:
                assigned[free_cols[c]] = free_rows[r]
    out = []
    for col, g in enumerate(gts):
        row = assigned.get(col)
        out.append(
            TargetResult(
                scene_id=target.scene_id,
                im_id=target.im_id,
                obj_id=target.obj_id,
                gt_index=g,
                est_index=None if row is None else top[row],
                score=None if row is None else ests[top[row]].score,
                error=math.inf if row is None else float(errors[row, col]),
                threshold=threshold,
                success=col in success,
            )
        )
    return out


def _matched_counts(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Number of GTs matched (inclusive threshold) at each threshold, for a multi-instance target.

    The matching only changes where the threshold crosses an error value, so it is evaluated at
    each distinct error and looked up for every threshold.
    """
    values = np.unique(errors[np.isfinite(errors)])
    if values.size == 0:
        return np.zeros(len(thresholds))
    counts = np.array([sum(g >= 0 for g in greedy_match(errors, v, inclusive=True)) for v in values])
    idx = np.searchsorted(values, thresholds, side="right") - 1
    return np.where(idx >= 0, counts[np.maximum(idx, 0)], 0).astype(np.float64)


def load_ground_truth(
    dataset_dir: Path | str, targets: Sequence[Target], split: str = "test"
) -> dict[int, BopScene]:
    """The scenes of DATASET_DIR/<split>/ that the targets refer to."""
    split_dir = Path(dataset_dir) / split
    return {s: load_scene(split_dir, s) for s in sorted({t.scene_id for t in targets})}


def score_dataset(
    dataset_dir: Path | str,
    estimates: Sequence[ResultRow | Mapping[str, Any]],
    split: str = "test",
    targets_filename: str = TARGETS_BOP19,
) -> Report:
    """Score in-memory estimates against DATASET_DIR (targets file, <split>/ GT, models/ meshes)."""
    dataset_dir = Path(dataset_dir)
    targets = load_targets(dataset_dir, targets_filename)
    scenes = load_ground_truth(dataset_dir, targets, split)
    registry = ObjectRegistry.from_models_dir(dataset_dir / "models", n_points=0)
    return score_estimates(estimates, targets, scenes, registry)


def score_results(
    dataset_dir: Path | str,
    results_csv: Path | str,
    split: str = "test",
    targets_filename: str = TARGETS_BOP19,
) -> Report:
    """Score a BOP19 results CSV against DATASET_DIR; the whole CSV is validated before scoring."""
    return score_dataset(dataset_dir, read_results_csv(results_csv), split, targets_filename)


def add_eval_results_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of `pvit6d eval-results DATASET_DIR RESULTS_CSV [--json]`."""
    parser.add_argument(
        "dataset_dir",
        type=Path,
        metavar="DATASET_DIR",
        help="BOP dataset folder (test_targets_bop19.json, test/, models/)",
    )
    parser.add_argument("results_csv", type=Path, metavar="RESULTS_CSV", help="BOP19 results CSV")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--split", default="test", help="split folder with the ground truth (default: test)")
    parser.add_argument(
        "--targets",
        default=TARGETS_BOP19,
        help="targets file inside DATASET_DIR (default: test_targets_bop19.json)",
    )
    return parser


def run_eval_results(args: argparse.Namespace) -> int:
    """Run eval-results; prints the table or the JSON. Returns 0, or 2 with the error on stderr."""
    try:
        report = score_results(
            args.dataset_dir, args.results_csv, split=args.split, targets_filename=args.targets
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"eval-results: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print(report.format_table())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = add_eval_results_arguments(
        argparse.ArgumentParser(
            prog="python -m pvit6d.evaluation.scoring", description="Score a BOP19 results CSV (ADD(-S) recall, AUC)."
        )
    )
    return run_eval_results(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
