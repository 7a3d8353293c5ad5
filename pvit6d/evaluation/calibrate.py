"""`pvit6d calibrate DATASET [DATASET ...]`: per-object confidence thresholds for promised precisions.

Predicts every target of the BOP split(s) as `pvit6d evaluate` does (the same code: GT visible boxes,
one view, the box fit unless --no-box-fit), marks each pose correct when its ADD(-S) error is under
10 % of the diameter, and finds for each object the lowest threshold whose accepted poses are correct
at the asked precision with a one-sided 95 % Wilson bound (pvit6d/calibration.py). Each pose is judged
as the service judges it: by the confidence of its refined class, against that class's threshold.
Prints a table per precision; --out writes the calibrations as JSON, --plot a reliability plot
(precision, its bound and recall against the threshold, one panel per object), --save stores them in
the checkpoint (calibration.json, its SHA-256 in model.json; other precisions already there are kept).
Calibrate on renderings or other data the model was not trained on, never on the data it will be judged on.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from pvit6d.calibration import Calibration, CalibrationSet, calibrate, wilson_lower_bound
from pvit6d.evaluation.evaluate import Pose, predict_and_score, split_poses
from pvit6d.geometry.box_fit import DEFAULT_BOX_FIT
from pvit6d.inference import PoseEstimator
from pvit6d.models.checkpoint import read_calibration, read_sidecar, save_calibration


def dataset_digest(dataset_dirs: Sequence[Path], split: str = "test") -> str:
    """SHA-256 over the names and bytes of every file of the split(s) and their targets files (sorted)."""
    h = hashlib.sha256()
    for root in dataset_dirs:
        files = sorted(p for p in (root / split).rglob("*") if p.is_file())
        files += sorted(root.glob("*targets*.json"))
        for path in files:
            h.update(str(path.relative_to(root)).encode() + b"\0")
            h.update(hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()


def format_calibration(calibration: Calibration) -> str:
    """A table: per object threshold, precision, its bound, recall kept, accepted / poses / targets."""
    lines = [f"precision {calibration.precision:g} (one-sided {calibration.confidence_level:.0%} "
             f"{calibration.bound} bound; correct: {calibration.correct_if})",
             f"{'obj':>5} {'threshold':>9} {'precision':>9} {'bound':>7} {'recall':>7} "
             f"{'accepted':>8} {'poses':>6} {'targets':>7}"]
    for obj_id, o in sorted(calibration.objects.items()):
        if o.threshold is None:
            lines.append(f"{obj_id:>5} {'none':>9} {'-':>9} {'-':>7} {0:>7.1%} {0:>8} {o.poses:>6} {o.targets:>7}"
                         "   cannot promise it: every pose of this object is rejected")
        else:
            lines.append(f"{obj_id:>5} {o.threshold:>9.3f} {o.precision:>9.1%} {o.precision_lower:>7.1%} "
                         f"{o.recall:>7.1%} {o.accepted:>8} {o.poses:>6} {o.targets:>7}")
    return "\n".join(lines)


def plot_reliability(poses: Sequence[Pose], targets: dict[int, int], calibrations: Sequence[Calibration],
                     path: Path, confidence_level: float = 0.95) -> Path:
    """Precision of the accepted poses (and its lower bound) and recall against the threshold, per object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = sorted(targets)
    cols = min(4, len(ids))
    rows = -(-len(ids) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False, sharex=True, sharey=True)
    grid = np.linspace(0, 1, 101)
    for ax, obj_id in zip(axes.flat, ids, strict=False):
        conf = np.array([c for o, c, _ in poses if o == obj_id])
        ok = np.array([k for o, _, k in poses if o == obj_id], bool)
        n = np.array([np.sum(conf >= g) for g in grid])
        c = np.array([np.sum(ok & (conf >= g)) for g in grid])
        with np.errstate(invalid="ignore", divide="ignore"):
            ax.plot(grid, np.where(n > 0, c / n, np.nan), label="precision")
        ax.plot(grid, [wilson_lower_bound(int(ci), int(ni), confidence_level) if ni else np.nan
                       for ci, ni in zip(c, n, strict=True)], "--", label="precision bound")
        ax.plot(grid, c / max(targets[obj_id], 1), label="recall")
        for cal in calibrations:
            ax.axhline(cal.precision, color="grey", lw=0.6)
            t = cal.objects[obj_id].threshold
            if t is not None:
                ax.axvline(t, color="black", lw=0.8, ls=":")
        ax.set_title(f"obj {obj_id} ({targets[obj_id]} targets)", fontsize=9)
        ax.set_ylim(0, 1.02)
    for ax in axes.flat[len(ids):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="lower left")
    fig.supxlabel("confidence threshold")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def calibrate_checkpoint(dataset_dirs: Sequence[str | Path], checkpoint: str | Path | None, precisions: Sequence[float],
                         confidence_level: float = 0.95, box_fit: bool = True, split: str = "test",
                         progress: bool = False) -> tuple[list[Calibration], list[Pose], dict[int, int], Path]:
    """Calibrations (one per precision) of a checkpoint on BOP split(s); also the poses and targets behind them."""
    dirs = [Path(d) for d in dataset_dirs]
    estimator = PoseEstimator.from_checkpoint(checkpoint, box_fit=DEFAULT_BOX_FIT if box_fit else None)
    poses: list[Pose] = []
    targets: dict[int, int] = {}
    for d in dirs:
        p, t = split_poses(predict_and_score(estimator, d, split=split, progress=progress))
        poses += p
        for obj_id, n in t.items():
            targets[obj_id] = targets.get(obj_id, 0) + n
    dataset = {"name": "+".join(d.resolve().name for d in dirs), "split": split,
               "sha256": dataset_digest(dirs, split), "targets": sum(targets.values()), "poses": len(poses),
               "box_fit": box_fit}
    date = datetime.now(timezone.utc).replace(microsecond=0).isoformat()
    calibrations = [calibrate(poses, targets, p, confidence_level, dataset, date) for p in precisions]
    return calibrations, poses, targets, estimator.checkpoint.path


def add_calibrate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset_dirs", nargs="+", metavar="DATASET",
                   help="BOP dataset folder(s) (test_targets_bop19.json, test/, models/); their poses are pooled")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the bundled default model)")
    p.add_argument("--precision", type=float, action="append", default=None,
                   help="a precision to promise, in (0, 1); repeat for several (default 0.9)")
    p.add_argument("--confidence-level", type=float, default=0.95, help="of the one-sided Wilson bound")
    p.add_argument("--out", default=None, help="write the calibrations as JSON here")
    p.add_argument("--plot", default=None, help="write the reliability plot (PNG) here")
    p.add_argument("--save", action="store_true", help="store the calibrations in the checkpoint (calibration.json)")
    p.add_argument("--no-box-fit", action="store_true", help="calibrate the network without the box fit")
    p.add_argument("--split", default="test")


def run_calibrate(args: argparse.Namespace) -> int:
    calibrations, poses, targets, ckpt = calibrate_checkpoint(
        args.dataset_dirs, args.checkpoint, args.precision or [0.9], args.confidence_level,
        not args.no_box_fit, args.split, progress=sys.stderr.isatty())
    for cal in calibrations:
        print(format_calibration(cal))
        missing = [o for o, t in sorted(cal.objects.items()) if t.threshold is None]
        if missing:
            print(f"objects that cannot promise {cal.precision:g}: {missing}")
    if args.out:
        out: dict[str, Any] = CalibrationSet(tuple(calibrations)).to_json()
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    if args.plot:
        plot_reliability(poses, targets, calibrations, Path(args.plot), args.confidence_level)
    if args.save:
        current = read_calibration(*read_sidecar(ckpt)) or CalibrationSet(())  # checksum checked, no model built
        for cal in calibrations:
            current = current.with_calibration(cal)
        print(f"saved: {save_calibration(ckpt, current)}")
    return 0
