"""Calibrations built by hand for the service tests: exact thresholds, known accepted / pose counts."""

from __future__ import annotations

import shutil
from pathlib import Path

from pvit6d.calibration import Calibration, CalibrationSet, ObjectThreshold
from pvit6d.models.checkpoint import save_calibration

# precision -> obj_id -> (threshold or None, accepted, poses) in the calibration set
Table = dict[float, dict[int, tuple[float | None, int, int]]]

# For the stub's objects 1 and 2: at 0.9 object 2 has no threshold, at 0.5 it is not listed at all.
STUB_TABLE: Table = {
    0.9: {1: (0.6, 30, 40), 2: (None, 0, 20)},
    0.75: {1: (0.3, 36, 40), 2: (0.5, 15, 20)},
    0.5: {1: (0.1, 40, 40)},
}


def object_threshold(threshold: float | None, accepted: int, poses: int, precision: float) -> ObjectThreshold:
    correct = round(accepted * precision) if threshold is not None else 0
    return ObjectThreshold(threshold=threshold, precision=correct / accepted if accepted else None,
                           precision_lower=precision if threshold is not None else None,
                           recall=correct / poses, accepted=accepted, correct=correct, targets=poses, poses=poses)


def calibration_set(table: Table) -> CalibrationSet:
    return CalibrationSet(tuple(
        Calibration(precision, {obj: object_threshold(*entry, precision) for obj, entry in objects.items()},
                    dataset={"name": "hand-made", "sha256": "0" * 64, "targets": 60}, date="2025-01-01T00:00:00Z")
        for precision, objects in table.items()))


def calibrated_copy(checkpoint: Path, destination: Path, table: Table) -> Path:
    """A copy of `checkpoint` carrying the calibration of `table` (checksummed in model.json)."""
    shutil.copytree(checkpoint, destination)
    save_calibration(destination, calibration_set(table))
    return destination
