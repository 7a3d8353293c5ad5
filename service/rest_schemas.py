"""REST wire models (pydantic): request bodies (checked strictly) and response shapes (for /docs).

Requests are validated in strict mode with unknown fields refused: a string where a number belongs,
a missing field or a typo'd key is a 400 `invalid_request` naming the field. Values (bbox length,
NaN, singular K, threshold range) are checked after, identically for REST and gRPC.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

_STRICT = ConfigDict(strict=True, extra="forbid")
UINT32_MAX = 2**32 - 1  # ids are uint32 in the gRPC contract


class Matrix3In(BaseModel):
    """K as the gRPC contract writes it: {"values": [9 numbers, row-major]}."""

    model_config = _STRICT
    values: list[float] = Field(description="3x3 camera matrix, 9 values, row-major",
                                json_schema_extra={"minItems": 9, "maxItems": 9})


_ROW = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
KRows = Annotated[list[list[float]], Field(json_schema_extra={"minItems": 3, "maxItems": 3, "items": _ROW})]
"""K as three nested rows (the shape is checked after, as invalid_intrinsics)."""


class CameraIn(BaseModel):
    """Either the four pinhole parameters or the full 3x3 matrix K (pixels)."""

    model_config = ConfigDict(strict=True, extra="forbid", json_schema_extra={
        "oneOf": [{"required": ["fx", "fy", "cx", "cy"]}, {"required": ["K"]}]})
    fx: float | None = Field(None, description="focal length x, px")
    fy: float | None = Field(None, description="focal length y, px")
    cx: float | None = Field(None, description="principal point x, px")
    cy: float | None = Field(None, description="principal point y, px")
    K: KRows | Matrix3In | None = Field(
        None, description="3x3 camera matrix: nested rows, or {\"values\": [9 row-major]} as over gRPC")

    @model_validator(mode="after")
    def _one_form(self) -> CameraIn:
        pinhole = [v is not None for v in (self.fx, self.fy, self.cx, self.cy)]
        if self.K is not None and any(pinhole):
            raise ValueError("give either fx, fy, cx, cy or K, not both")
        if self.K is None and not all(pinhole):
            raise ValueError("give fx, fy, cx, cy (all four) or K")
        return self

    def matrix(self) -> list[list[float]] | list[float] | None:
        """K as nested rows or 9 row-major values (service.domain.camera_matrix takes both); None without K."""
        return self.K.values if isinstance(self.K, Matrix3In) else self.K


class DetectionIn(BaseModel):
    model_config = _STRICT
    obj_id: int = Field(description="object id of the detector's class", ge=0, le=UINT32_MAX)
    bbox: list[float] = Field(description="[x, y, w, h] in pixels", json_schema_extra={"minItems": 4, "maxItems": 4})
    score: float | None = Field(None, description="detector score")


class PoseRequestIn(BaseModel):
    """The `request` part of a multipart POST (the image travels in the `image` part)."""

    model_config = _STRICT
    camera: CameraIn
    detections: list[DetectionIn]
    min_confidence: float | None = Field(None, description="one threshold in [0, 1] for every object; unset: "
                                         "the server default", json_schema_extra={"minimum": 0, "maximum": 1})
    min_precision: float | None = Field(None, description="the calibrated per-object thresholds promising this "
                                        "precision (one of the model's, GET /v1/model); unset: the server "
                                        "default; not together with min_confidence",
                                        json_schema_extra={"exclusiveMinimum": 0, "exclusiveMaximum": 1})
    views: int | None = Field(None, description="test-time crop views per detection, 1, 3, 5 or 9 (more: slower, "
                              "usually more accurate); unset: the server's PVIT6D_VIEWS")
    box_fit: bool | None = Field(None, description="fit each translation to its detection box (for tight "
                                 "boxes); unset: the server's PVIT6D_BOX_FIT")
    image_id: str | int | None = Field(None, description="echoed back")


class PoseRequestJSON(PoseRequestIn):
    """An application/json POST: the request fields plus the image, base64-encoded PNG or JPEG."""

    image_base64: str | None = Field(None, description="PNG or JPEG bytes, base64 (a data: URL prefix is accepted)")


class PoseOut(BaseModel):
    detection: int = Field(description="index into the request's detections")
    obj_id: int = Field(description="refined class (argmax of the confidence head)")
    detected_obj_id: int = Field(description="the class the detector gave")
    confidence: float = Field(description="confidence of obj_id, in [0, 1]")
    detected_confidence: float = Field(description="confidence of detected_obj_id, in [0, 1]")
    R: list[float] = Field(description="rotation model -> camera, 9 values, row-major")
    t: list[float] = Field(description="translation model -> camera, millimetres")
    t_m: list[float] = Field(description="translation model -> camera, metres")
    quaternion: list[float] = Field(description="rotation as a unit quaternion w, x, y, z")
    threshold: float = Field(description="the threshold applied: its object's calibrated one, or the global one")
    calibrated_precision: float | None = Field(description="the precision the calibrated threshold promises; "
                                               "null when a global threshold applied")


class RejectedOut(BaseModel):
    detection: int
    obj_id: int = Field(description="refined class for below_threshold, else the detected class")
    detected_obj_id: int
    confidence: float | None = Field(description="null when no pose was computed")
    reason: Literal["below_threshold", "not_calibrated", "unknown_object", "box_outside_image"]
    threshold: float | None = Field(None, description="the threshold missed (below_threshold); else null")
    calibrated_precision: float | None = Field(None, description="the calibrated precision judged at "
                                               "(below_threshold, not_calibrated); null for a global threshold")


class ModelSummaryOut(BaseModel):
    name: str | None
    variant: str | None
    precision: str | None
    weights_sha256: str | None


class PosesResponse(BaseModel):
    image_id: str | None
    poses: list[PoseOut]
    rejected: list[RejectedOut]
    timings_ms: dict[str, float] = Field(description="decode, preprocess, queue, inference, postprocess, total")
    model: ModelSummaryOut
    min_confidence: float | None = Field(description="the global threshold applied; null when calibrated "
                                         "per-object thresholds applied")
    min_precision: float | None = Field(description="the calibrated precision applied; null for a global threshold")


class ErrorDetail(BaseModel):
    code: str = Field(description="stable machine-readable code")
    message: str = Field(description="what was wrong")


class ErrorResponse(BaseModel):
    error: ErrorDetail


class ObjectOut(BaseModel):
    obj_id: int
    name: str
    diameter: float = Field(description="mm")
    extent: list[float] = Field(description="box size x, y, z in mm")
    box_min: list[float] = Field(description="box minimum corner x, y, z in mm (model frame)")
    symmetric: bool


class ObjectsResponse(BaseModel):
    objects: list[ObjectOut]


class ModelResponse(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str | None = None
    variant: str | None = None
    obj_ids: list[int] = []
    device: str | None = None
    precision: str | None = None
    weights_sha256: str | None = None


class HealthResponse(BaseModel):
    status: str


def format_validation_errors(errors: list[dict[str, Any]], limit: int = 3) -> str:
    """'detections[0].bbox: Input should be a valid list; ...' without echoing input values."""
    parts = []
    for e in errors[:limit]:
        loc = ""
        for p in e.get("loc", ()):
            loc += f"[{p}]" if isinstance(p, int) else (f".{p}" if loc else str(p))
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{loc or 'body'}: {msg}")
    more = f" (and {len(errors) - limit} more)" if len(errors) > limit else ""
    return "; ".join(parts) + more
