"""Calibrated confidence: per object, the lowest threshold whose accepted poses are correct at a promised precision.

A pose is *correct* when its ADD(-S) error is under 10 % of the object's diameter. For one object and
one asked precision p, the poses of a calibration set are sorted by confidence; accepting those with
confidence >= tau gives n accepted poses of which c are correct. The threshold is the lowest tau whose
one-sided lower confidence bound (Wilson score, 95 % by default) of c / n is at least p, so that a
threshold supported by 12 poses is not trusted like one supported by 1,200: with every pose correct,
n = 12 gives a bound of 0.816 and n = 24 one of 0.899, neither enough for 0.9; n = 25 gives 0.902. An
object whose poses never
reach the bound gets no threshold: the service then rejects all its poses as `not_calibrated`.

A checkpoint may carry calibrations for several precisions (`CalibrationSet`, in calibration.json beside
model.json, whose SHA-256 the sidecar records; see pvit6d/models/checkpoint.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from statistics import NormalDist
from typing import Any

CALIBRATION_FILE = "calibration.json"
FORMAT = "pvit6d.calibration"


class CalibrationError(ValueError):
    """A calibration that cannot be made or read: bad precision, bad file contents, unknown precision asked."""


def wilson_lower_bound(correct: int, n: int, confidence: float = 0.95) -> float:
    """One-sided lower bound of a success rate (Wilson score interval) at the given confidence; 0 for n = 0."""
    if n <= 0:
        return 0.0
    if not 0 <= correct <= n:
        raise CalibrationError(f"correct must lie in [0, n={n}], got {correct}")
    z = NormalDist().inv_cdf(confidence)
    p = correct / n
    centre = p + z * z / (2 * n)
    spread = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, (centre - spread) / (1 + z * z / n))


@dataclass(frozen=True)
class ObjectThreshold:
    """One object's calibration at one precision. threshold None: the precision cannot be promised."""

    threshold: float | None
    precision: float | None  # c / n of the accepted poses at the threshold (None: no threshold)
    precision_lower: float | None  # its lower confidence bound (>= the asked precision)
    recall: float  # correct accepted poses / targets (0 without a threshold)
    accepted: int
    correct: int
    targets: int  # targets of this object in the calibration set (with or without a pose)
    poses: int  # poses of this object in the calibration set


def calibrate_object(confidences: Sequence[float], correct: Sequence[bool], targets: int, precision: float,
                     confidence_level: float = 0.95) -> ObjectThreshold:
    """The lowest threshold over one object's poses (confidence, correct) whose precision bound reaches `precision`."""
    if len(confidences) != len(correct):
        raise CalibrationError(f"{len(confidences)} confidences but {len(correct)} correctness flags")
    order = sorted(range(len(confidences)), key=lambda i: -confidences[i])
    best: ObjectThreshold | None = None
    n = c = 0
    for k, i in enumerate(order):
        n += 1
        c += bool(correct[i])
        if k + 1 < len(order) and confidences[order[k + 1]] == confidences[i]:
            continue  # a threshold accepts every pose of equal confidence
        lower = wilson_lower_bound(c, n, confidence_level)
        if lower >= precision:  # lower thresholds come later: the last that passes is the lowest
            best = ObjectThreshold(float(confidences[i]), c / n, lower, c / max(targets, 1), n, c, targets,
                                   len(order))
    return best or ObjectThreshold(None, None, None, 0.0, 0, 0, targets, len(order))


@dataclass(frozen=True)
class Calibration:
    """Per-object thresholds for one asked precision, and where they came from."""

    precision: float  # the precision asked (share of accepted poses that are correct)
    objects: dict[int, ObjectThreshold]  # obj_id -> threshold
    confidence_level: float = 0.95
    bound: str = "wilson"
    correct_if: str = "ADD(-S) < 0.1 d"
    dataset: dict[str, Any] = field(default_factory=dict)  # {"name", "sha256", "targets"}
    date: str = ""  # ISO 8601, UTC

    def threshold(self, obj_id: int) -> ObjectThreshold | None:
        """The object's entry (None if the object was not in the calibration set)."""
        return self.objects.get(int(obj_id))

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["objects"] = {str(k): asdict(v) for k, v in sorted(self.objects.items())}
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Calibration:
        try:
            objects = {int(k): ObjectThreshold(**v) for k, v in data["objects"].items()}
            values = {k: v for k, v in data.items() if k != "objects"}
            calibration = cls(objects=objects, **values)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"malformed calibration entry: {exc}") from exc
        _check_precision(calibration.precision)
        return calibration


def calibrate(poses: Sequence[tuple[int, float, bool]], targets: dict[int, int], precision: float,
              confidence_level: float = 0.95, dataset: dict[str, Any] | None = None, date: str = "") -> Calibration:
    """Thresholds for every object of `targets` from (obj_id, confidence, correct) poses."""
    _check_precision(precision)
    if not 0.5 <= confidence_level < 1:
        raise CalibrationError(f"confidence_level must lie in [0.5, 1), got {confidence_level}")
    objects = {}
    for obj_id, n in sorted(targets.items()):
        mine = [(conf, ok) for o, conf, ok in poses if o == obj_id]
        objects[int(obj_id)] = calibrate_object([m[0] for m in mine], [m[1] for m in mine], n, precision,
                                                confidence_level)
    return Calibration(precision, objects, confidence_level, dataset=dict(dataset or {}), date=date)


def _check_precision(precision: float) -> None:
    if not (isinstance(precision, int | float) and 0 < precision < 1):
        raise CalibrationError(f"a calibration precision must lie in (0, 1), got {precision!r}")


@dataclass(frozen=True)
class CalibrationSet:
    """The calibrations a model carries, one per asked precision."""

    calibrations: tuple[Calibration, ...]

    def __post_init__(self) -> None:
        precisions = [c.precision for c in self.calibrations]
        if len(set(precisions)) != len(precisions):
            raise CalibrationError(f"one calibration per precision, got precisions {precisions}")

    @property
    def precisions(self) -> tuple[float, ...]:
        """The stored precisions, highest first."""
        return tuple(sorted((c.precision for c in self.calibrations), reverse=True))

    @property
    def default_precision(self) -> float:
        """The highest stored precision (applied when a request asks for none)."""
        return self.precisions[0]

    def get(self, precision: float | None = None) -> Calibration:
        """The calibration of a stored precision (default: the highest); CalibrationError for another."""
        wanted = self.default_precision if precision is None else precision
        for c in self.calibrations:
            if math.isclose(c.precision, wanted, abs_tol=1e-9):
                return c
        raise CalibrationError(f"no calibration for precision {precision!r}; this model has {list(self.precisions)}")

    def with_calibration(self, calibration: Calibration) -> CalibrationSet:
        """A copy where `calibration` replaces the one of its precision, or is added."""
        kept = [c for c in self.calibrations if not math.isclose(c.precision, calibration.precision, abs_tol=1e-9)]
        return CalibrationSet(tuple(sorted([*kept, calibration], key=lambda c: -c.precision)))

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "calibrations": [c.to_json() for c in self.calibrations]}

    @classmethod
    def from_json(cls, data: Any) -> CalibrationSet:
        if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("calibrations"), list):
            raise CalibrationError(f"not a {FORMAT} document")
        if not data["calibrations"]:
            raise CalibrationError("a calibration file needs at least one calibration")
        return cls(tuple(Calibration.from_json(c) for c in data["calibrations"]))


@dataclass(frozen=True)
class ThresholdCheck:
    """How one object's stored threshold fared on another set of poses (e.g. real images after renderings)."""

    threshold: float | None
    promised: float  # the calibration's precision
    calibrated_precision: float | None  # the precision the calibration set measured at the threshold
    accepted: int
    correct: int
    targets: int
    poses: int

    @property
    def precision(self) -> float | None:
        """Share of the accepted poses that are correct (None when nothing was accepted)."""
        return self.correct / self.accepted if self.accepted else None

    @property
    def recall(self) -> float:
        """Correct accepted poses / targets."""
        return self.correct / max(self.targets, 1)


def check_calibration(calibration: Calibration, poses: Sequence[tuple[int, float, bool]],
                      targets: dict[int, int]) -> dict[int, ThresholdCheck]:
    """Apply stored thresholds to (obj_id, confidence, correct) poses: per object what is accepted and correct.

    An object without a threshold (or missing from the calibration) accepts nothing, as the service does.
    """
    out = {}
    for obj_id, n in sorted(targets.items()):
        entry = calibration.threshold(obj_id)
        threshold = None if entry is None else entry.threshold
        mine = [(conf, ok) for o, conf, ok in poses if o == obj_id]
        kept = [ok for conf, ok in mine if threshold is not None and conf >= threshold]
        out[int(obj_id)] = ThresholdCheck(threshold, calibration.precision, None if entry is None else entry.precision,
                                          len(kept), sum(kept), n, len(mine))
    return out
