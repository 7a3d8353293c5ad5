"""Which confidence threshold each pose is judged by: one global number, or calibrated per-object thresholds.

A model may carry calibrations (pvit6d/calibration.py: per object, the lowest confidence whose accepted
poses are correct at a promised precision). `ThresholdPolicy.resolve` turns the settings
(PVIT6D_MIN_CONFIDENCE: a number, `calibrated` or `auto`; PVIT6D_MIN_PRECISION) into the server's
default once the model is known: `auto` means `calibrated` when the model carries a calibration and 0
otherwise. A setting the model cannot honour (`calibrated` without a calibration, a precision it does
not carry) raises ThresholdSettingsError, which fails the model load (the service stays not ready).

Per request (`ThresholdPolicy.for_request`): `min_confidence` applies that global number; otherwise
`min_precision` (or the server's default) picks a stored calibration, whose thresholds apply per object
(the refined object of each pose). An object the calibration gives no threshold, or does not list, has
every pose rejected as `not_calibrated`. A request setting both fields is refused
(`conflicting_thresholds`); a precision the model does not carry is `unknown_precision`.
"""

from __future__ import annotations

from dataclasses import dataclass

from pvit6d.calibration import Calibration, CalibrationError, CalibrationSet
from service.errors import invalid

NOT_CALIBRATED = "not_calibrated"
BELOW_THRESHOLD = "below_threshold"


class ThresholdSettingsError(ValueError):
    """PVIT6D_MIN_CONFIDENCE / PVIT6D_MIN_PRECISION ask for something the loaded model does not carry."""


def precision_label(precision: float) -> str:
    """The metric label of a stored precision: 0.9 -> '0.9'."""
    return format(precision, "g")


@dataclass(frozen=True)
class Threshold:
    """The threshold one pose is judged by. value None: its object has no calibrated threshold (rejected,
    `not_calibrated`); precision: the calibrated precision behind it (None for a global number)."""

    value: float | None
    precision: float | None

    def judge(self, confidence: float) -> str | None:
        """None when the pose is accepted, else the rejection reason."""
        if self.value is None:
            return NOT_CALIBRATED
        return None if confidence >= self.value else BELOW_THRESHOLD


@dataclass(frozen=True)
class RequestThresholds:
    """How one request's poses are judged: a global number (calibration None) or one calibration."""

    min_confidence: float | None
    calibration: Calibration | None = None

    @property
    def min_precision(self) -> float | None:
        """The calibrated precision applied (None when a global number applies)."""
        return None if self.calibration is None else self.calibration.precision

    def for_object(self, obj_id: int) -> Threshold:
        if self.calibration is None:
            assert self.min_confidence is not None
            return Threshold(self.min_confidence, None)
        entry = self.calibration.threshold(obj_id)
        return Threshold(None if entry is None else entry.threshold, self.calibration.precision)


@dataclass(frozen=True)
class ThresholdPolicy:
    """The server's default thresholds and the model's calibrations, resolved once the model is known."""

    default: RequestThresholds
    calibrations: CalibrationSet | None

    @classmethod
    def resolve(cls, min_confidence: float | str, min_precision: float | None,
                calibrations: CalibrationSet | None) -> ThresholdPolicy:
        """From the settings' values and the model's calibrations (None: it has none)."""
        if min_confidence == "auto":
            min_confidence = "calibrated" if calibrations is not None or min_precision is not None else 0.0
        if min_confidence != "calibrated":
            if min_precision is not None:
                raise ThresholdSettingsError(
                    f"PVIT6D_MIN_PRECISION={min_precision:g} needs calibrated thresholds, but "
                    f"PVIT6D_MIN_CONFIDENCE={min_confidence} sets a global one: unset one of them")
            return cls(RequestThresholds(float(min_confidence)), calibrations)
        if calibrations is None:
            asked = ("PVIT6D_MIN_PRECISION=" + precision_label(min_precision) if min_precision is not None
                     else "PVIT6D_MIN_CONFIDENCE=calibrated")
            raise ThresholdSettingsError(
                f"{asked} asks for calibrated thresholds, but the model carries no calibration (calibration.json, "
                f"written by `pvit6d calibrate`): unset it, or set PVIT6D_MIN_CONFIDENCE to a number")
        try:
            calibration = calibrations.get(min_precision)
        except CalibrationError:
            raise ThresholdSettingsError(
                f"PVIT6D_MIN_PRECISION={min_precision:g}, but the model carries calibrations for precisions "
                f"{', '.join(map(precision_label, calibrations.precisions))} only") from None
        return cls(RequestThresholds(None, calibration), calibrations)

    @property
    def precisions(self) -> tuple[float, ...]:
        """The stored precisions, highest first (empty without a calibration)."""
        return () if self.calibrations is None else self.calibrations.precisions

    def for_request(self, min_confidence: float | None, min_precision: float | None) -> RequestThresholds:
        """A request's thresholds (its values already range-checked); ServiceError `unknown_precision`."""
        if min_confidence is not None:
            return RequestThresholds(min_confidence)
        if min_precision is None:
            return self.default
        if self.calibrations is None:
            raise invalid("unknown_precision", f"min_precision {min_precision:g} asks for calibrated thresholds, "
                                               f"but this model carries no calibration: send min_confidence instead")
        try:
            return RequestThresholds(None, self.calibrations.get(min_precision))
        except CalibrationError:
            raise invalid("unknown_precision", f"min_precision must be one of the model's calibrated precisions "
                                               f"{', '.join(map(precision_label, self.precisions))}, got "
                                               f"{min_precision:g}") from None
