"""BOP19 pose results CSV: writer and strict reader.

Format (one estimate per line, header required):

    scene_id,im_id,obj_id,score,R,t,time
    2,3,5,0.81,r11 r12 r13 r21 r22 r23 r31 r32 r33,tx ty tz,0.12

R is row-major (9 space-separated floats), t in mm (3 floats), time in seconds for the whole
image and the same on every line of that image (-1 = unknown, as BOP allows). The reader checks
the whole file before returning anything and raises `ResultsFormatError` naming the line number
and the field; R must be a rotation (orthonormal, det +1) to `ROTATION_TOLERANCE`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
FIELDS = tuple(HEADER.split(","))
ROTATION_TOLERANCE = 1e-3
"""Largest allowed |R R^T - I| entry and |det R - 1| (results are often written with ~6 digits)."""
UNKNOWN_TIME = -1.0


class ResultsFormatError(ValueError):
    """A results CSV that breaks the BOP19 format; `line` (1-based) and `field` say where."""

    def __init__(self, message: str, line: int | None = None, field: str | None = None) -> None:
        super().__init__(message)
        self.line = line
        self.field = field


class InvalidRotationError(ValueError):
    """A matrix that is not a rotation (wrong shape, non-finite, not orthonormal, or det != +1)."""


def check_rotation(R: Any, tolerance: float = ROTATION_TOLERANCE) -> np.ndarray:
    """Return R as float64 (3, 3) or raise InvalidRotationError saying what is wrong."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise InvalidRotationError(f"rotation must have shape (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise InvalidRotationError(f"rotation has non-finite entries: {R.tolist()}")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > tolerance:
        raise InvalidRotationError(f"rotation is not orthonormal (max |R R^T - I| = {err:.3g} > {tolerance})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tolerance:
        raise InvalidRotationError(f"rotation has det {det:.6g}, expected +1 (a reflection?)")
    return R


@dataclass(frozen=True, eq=False)
class ResultRow:
    """One row of a BOP19 results CSV (a pose estimate): x_cam = R x_model + t; R (3, 3), t (3,) mm; time s
    per image (-1 unknown). (The service's per-detection answer is pvit6d.inference.PoseEstimate.)"""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = UNKNOWN_TIME

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any], where: str = "estimate") -> ResultRow:
        """From a dict with scene_id, im_id, obj_id, score, R (3x3 or 9), t (3 mm), optional time."""
        try:
            R = np.asarray(m["R"], dtype=np.float64).reshape(3, 3)
            t = np.asarray(m["t"], dtype=np.float64).reshape(3)
            est = cls(
                int(m["scene_id"]),
                int(m["im_id"]),
                int(m["obj_id"]),
                float(m["score"]),
                R,
                t,
                float(m.get("time", UNKNOWN_TIME)),
            )
        except KeyError as exc:
            raise ValueError(f"{where}: missing key {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from exc
        est.validate(where)
        return est

    def validate(self, where: str = "estimate") -> None:
        """Raise ValueError unless score, t and time are finite and R is a rotation."""
        try:
            check_rotation(self.R)
        except InvalidRotationError as exc:
            raise InvalidRotationError(f"{where}: {exc}") from exc
        t = np.asarray(self.t)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"{where}: t must be 3 finite numbers (mm), got {t.tolist()}")
        if not math.isfinite(self.score):
            raise ValueError(f"{where}: score must be finite, got {self.score}")
        if not math.isfinite(self.time) or (self.time < 0 and self.time != UNKNOWN_TIME):
            raise ValueError(f"{where}: time must be >= 0 s or -1 (unknown), got {self.time}")


def _check_times(estimates: Iterable[tuple[int, ResultRow]], line_numbers: bool) -> None:
    times: dict[tuple[int, int], tuple[float, int]] = {}
    for n, e in estimates:
        key = (e.scene_id, e.im_id)
        if key in times and times[key][0] != e.time:
            first_t, first_n = times[key]
            what = "line" if line_numbers else "estimate"
            raise ResultsFormatError(
                f"{what} {n}: field 'time' is {e.time} but {what} {first_n} gives {first_t} for scene "
                f"{key[0]} image {key[1]}; BOP needs the same time on every line of an image",
                line=n if line_numbers else None,
                field="time",
            )
        times.setdefault(key, (e.time, n))


def format_results_csv(estimates: Iterable[ResultRow | Mapping[str, Any]]) -> str:
    """The CSV text (header + one line per estimate; floats written with full precision)."""
    ests = [
        e if isinstance(e, ResultRow) else ResultRow.from_mapping(e, f"estimate {k}")
        for k, e in enumerate(estimates)
    ]
    for k, e in enumerate(ests):
        e.validate(f"estimate {k}")
    _check_times(enumerate(ests), line_numbers=False)
    lines = [HEADER]
    for e in ests:
        R = " ".join(repr(float(v)) for v in np.asarray(e.R, dtype=np.float64).reshape(9))
        t = " ".join(repr(float(v)) for v in np.asarray(e.t, dtype=np.float64).reshape(3))
        time = "-1" if e.time == UNKNOWN_TIME else repr(float(e.time))
        lines.append(f"{e.scene_id},{e.im_id},{e.obj_id},{float(e.score)!r},{R},{t},{time}")
    return "\n".join(lines) + "\n"


def write_results_csv(path: Path | str, estimates: Iterable[ResultRow | Mapping[str, Any]]) -> Path:
    """Write a BOP19 results CSV (validates first; raises if an image has two different times)."""
    path = Path(path)
    text = format_results_csv(estimates)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _parse_int(text: str, n: int, field: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise ResultsFormatError(
            f"line {n}: field {field!r} must be an integer, got {text!r}", line=n, field=field
        ) from None


def _parse_floats(text: str, count: int, n: int, field: str) -> np.ndarray:
    parts = text.split()
    if len(parts) != count:
        raise ResultsFormatError(
            f"line {n}: field {field!r} must hold {count} space-separated numbers, "
            f"got {len(parts)}: {text!r}",
            line=n,
            field=field,
        )
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ResultsFormatError(
            f"line {n}: field {field!r} has a value that is not a number: {text!r}", line=n, field=field
        ) from None
    if not np.all(np.isfinite(values)):
        raise ResultsFormatError(
            f"line {n}: field {field!r} has a non-finite value: {text!r}", line=n, field=field
        )
    return values


def parse_results_line(line: str, n: int) -> ResultRow:
    """One data line (1-based line number n for messages) -> ResultRow."""
    parts = line.split(",")
    if len(parts) != len(FIELDS):
        if len(parts) < len(FIELDS):
            field, what = FIELDS[len(parts)], f"field {FIELDS[len(parts)]!r} is missing"
        else:
            field, what = FIELDS[-1], f"extra text after field {FIELDS[-1]!r}"
        raise ResultsFormatError(
            f"line {n}: expected {len(FIELDS)} comma-separated fields ({HEADER}), got {len(parts)}: {what}",
            line=n,
            field=field,
        )
    f = dict(zip(FIELDS, parts, strict=True))
    scene_id = _parse_int(f["scene_id"], n, "scene_id")
    im_id = _parse_int(f["im_id"], n, "im_id")
    obj_id = _parse_int(f["obj_id"], n, "obj_id")
    score = float(_parse_floats(f["score"], 1, n, "score")[0])
    R = _parse_floats(f["R"], 9, n, "R").reshape(3, 3)
    try:
        check_rotation(R)
    except InvalidRotationError as exc:
        raise ResultsFormatError(f"line {n}: field 'R': {exc}", line=n, field="R") from None
    t = _parse_floats(f["t"], 3, n, "t")
    time = float(_parse_floats(f["time"], 1, n, "time")[0])
    if time < 0 and time != UNKNOWN_TIME:
        raise ResultsFormatError(
            f"line {n}: field 'time' must be >= 0 s or -1 (unknown), got {time}", line=n, field="time"
        )
    return ResultRow(scene_id, im_id, obj_id, score, R, t, time)


def read_results_csv(path: Path | str) -> list[ResultRow]:
    """Read and validate a whole BOP19 results CSV; raises ResultsFormatError (line, field) on any fault."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results CSV not found: {path}")
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as exc:
        raise ResultsFormatError(f"{path}: not a text file ({exc})", line=None) from exc
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines or lines[0].strip().replace(" ", "") != HEADER:
        first = lines[0] if lines else ""
        raise ResultsFormatError(
            f"{path}: line 1 must be the header {HEADER!r}, got {first!r}", line=1, field="header"
        )
    estimates = []
    for n, line in enumerate(lines[1:], start=2):
        try:
            estimates.append(parse_results_line(line, n))
        except ResultsFormatError as exc:
            raise ResultsFormatError(f"{path}: {exc}", line=exc.line, field=exc.field) from None
    try:
        _check_times(((k + 2, e) for k, e in enumerate(estimates)), line_numbers=True)
    except ResultsFormatError as exc:
        raise ResultsFormatError(f"{path}: {exc}", line=exc.line, field=exc.field) from None
    return estimates
