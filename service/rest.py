"""The REST transport (FastAPI): wire format <-> PoseService, errors -> the HTTP table (errors.py).

Routes: POST /v1/poses (multipart `image` + `request` JSON, or application/json with image_base64),
POST /v1/poses/render (same request, PNG answer), GET /v1/objects, GET /v1/model, GET /healthz/live,
GET /healthz/ready (also /v2/health/live and /v2/health/ready), GET /metrics, and the pages /docs and /ui
(service/ui.py: Swagger UI and the service's own page, both without outside assets).

Bodies are read here, not by FastAPI: a Content-Length over the limit is answered 413 before a byte
is read, and a chunked body is counted as it streams and refused once it passes the limit. A client
that disconnects while its request waits has its queued RoIs dropped.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
import logging
import math
import time
from collections.abc import Awaitable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.auth import TokenCheck
from service.domain import PoseRequest, PoseResult, build_request, camera_matrix
from service.errors import ErrorKind, ServiceError, internal, invalid
from service.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from service.metrics import ServiceMetrics
from service.multipart_body import parse_form
from service.pose_service import PoseService
from service.render import render_png
from service.rest_schemas import (
    ErrorResponse,
    HealthResponse,
    ModelResponse,
    ObjectsResponse,
    PoseRequestIn,
    PoseRequestJSON,
    PosesResponse,
    format_validation_errors,
)
from service.settings import ServiceSettings
from service.ui import add_pages

log = logging.getLogger("pvit6d.service.rest")
TIMEOUT_HEADER = "x-request-timeout-ms"
MAX_TIMEOUT_MS = 24 * 3600 * 1000.0
DRAIN_FACTOR = 4
"""After an early error answer, at most DRAIN_FACTOR * max_body_bytes of the unread body are read (and
discarded) so the client gets the answer on an open connection; a longer body closes the connection."""


class ClientGone(Exception):
    """The HTTP client disconnected before its answer was ready."""


def error_response(err: ServiceError, close: bool = False) -> JSONResponse:
    """The error body with its status; `close` ends the connection after it (see finish_body)."""
    headers = {}
    if close:
        headers["Connection"] = "close"
    if err.retry_after_s is not None:
        headers["Retry-After"] = str(err.retry_after_s)
    if err.kind == ErrorKind.UNAUTHENTICATED:
        headers["WWW-Authenticate"] = 'Bearer realm="pvit6d"'
    return JSONResponse(err.body(), status_code=err.http_status, headers=headers)


def parse_timeout(value: str | None, now: float) -> float | None:
    """X-Request-Timeout-Ms -> a time.monotonic() deadline (None without the header)."""
    if value is None:
        return None
    try:
        ms = float(value)
    except ValueError:
        raise invalid("invalid_timeout",
                      f"{TIMEOUT_HEADER} must be a number of milliseconds, got {value[:40]!r}") from None
    if not math.isfinite(ms) or ms <= 0 or ms > MAX_TIMEOUT_MS:
        raise invalid("invalid_timeout", f"{TIMEOUT_HEADER} must be in (0, {MAX_TIMEOUT_MS:.0f}] ms, got {ms}")
    return now + ms / 1000.0


async def read_body(request: Request, max_bytes: int) -> bytes:
    """The whole body, or 413 `body_too_large` as soon as it is known to exceed max_bytes."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise invalid("invalid_request", "Content-Length is not an integer") from None
        if n > max_bytes:
            raise ServiceError(ErrorKind.TOO_LARGE, "body_too_large",
                               f"the request body is {n} bytes; the limit is {max_bytes} bytes")
    chunks, total = [], 0
    while True:
        message = await request.receive()
        if message["type"] != "http.request":
            raise ClientGone()
        chunk, more = message.get("body", b""), message.get("more_body", False)
        total += len(chunk)
        if total > max_bytes:
            request.state.body_read = not more  # no more body to come: nothing left to drain
            raise ServiceError(ErrorKind.TOO_LARGE, "body_too_large",
                               f"the request body exceeds the limit of {max_bytes} bytes")
        chunks.append(chunk)
        if not more:
            break
    request.state.body_read = True
    return b"".join(chunks)


async def finish_body(request: Request, max_bytes: int) -> bool:
    """After an answer given before the body was read whole: True if the rest of the body is at most
    `max_bytes` (uvicorn discards it, the connection stays open), False to close the connection instead.

    A declared Content-Length is trusted (nothing is read here); a chunked body is read and discarded
    up to `max_bytes`. Closing at once would often lose the answer itself: a client still sending
    gets a connection reset instead.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            return int(declared) <= max_bytes
        except ValueError:
            return False
    total = 0
    while True:
        message = await request.receive()
        if message["type"] != "http.request":
            return False  # the client went away
        total += len(message.get("body", b""))
        if total > max_bytes:
            return False
        if not message.get("more_body", False):
            return True


def _json_loads(data: bytes, what: str) -> Any:
    try:
        return json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise invalid("invalid_json", f"{what} is not valid JSON: {exc}") from None


def _validate(model: type[PoseRequestIn], data: Any, what: str) -> PoseRequestIn:
    try:
        return model.model_validate(data, strict=True)
    except ValidationError as exc:
        raise invalid("invalid_request", f"{what}: {format_validation_errors(exc.errors())}") from None


def _b64(value: str) -> bytes:
    if value.startswith("data:"):
        _, _, value = value.partition(",")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise invalid("invalid_base64", "image_base64 is not valid base64") from None


async def parse_pose_request(request: Request, settings: ServiceSettings, deadline: float | None) -> PoseRequest:
    """Read and check the body of POST /v1/poses (multipart or JSON) -> PoseRequest."""
    content_type = request.headers.get("content-type", "")
    media = content_type.split(";", 1)[0].strip().lower()
    if media not in ("multipart/form-data", "application/json"):
        # refuse before reading: nothing the body holds can be used
        raise invalid("unsupported_media_type", f"Content-Type must be multipart/form-data or application/json, "
                                                f"got {media[:60]!r}")
    body = await read_body(request, settings.max_body_bytes)
    if media == "multipart/form-data":
        parts = parse_form(body, content_type)
        if "image" not in parts:
            raise invalid("missing_image", "multipart body lacks the 'image' part (PNG or JPEG bytes)")
        if "request" not in parts:
            raise invalid("invalid_request", "multipart body lacks the 'request' part (JSON)")
        unknown = sorted(set(parts) - {"image", "request"})
        if unknown:
            raise invalid("invalid_request", f"unknown multipart parts {unknown}; expected 'image' and 'request'")
        body_model: PoseRequestIn = _validate(PoseRequestIn, _json_loads(parts["request"], "the 'request' part"),
                                              "request")
        image = parts["image"]
    else:
        body_model = _validate(PoseRequestJSON, _json_loads(body, "the body"), "body")
        assert isinstance(body_model, PoseRequestJSON)
        if body_model.image_base64 is None:
            raise invalid("missing_image", "the JSON body lacks image_base64 (base64 PNG or JPEG)")
        image = _b64(body_model.image_base64)
    cam = body_model.camera
    K = camera_matrix(cam.fx, cam.fy, cam.cx, cam.cy, K=cam.matrix())
    return build_request(image, K, [(d.obj_id, d.bbox, d.score) for d in body_model.detections],
                         max_detections=settings.max_detections, min_confidence=body_model.min_confidence,
                         image_id=body_model.image_id, deadline=deadline, transport="rest",
                         views=body_model.views, box_fit=body_model.box_fit,
                         min_precision=body_model.min_precision)


def poses_body(result: PoseResult) -> dict[str, Any]:
    """PoseResult -> the JSON answer of POST /v1/poses (PosesResponse)."""
    return {
        "image_id": result.image_id,
        "poses": [{"detection": p.detection, "obj_id": p.obj_id, "detected_obj_id": p.detected_obj_id,
                   "confidence": p.confidence, "detected_confidence": p.detected_confidence, "R": list(p.R),
                   "t": list(p.t), "t_m": list(p.t_m), "quaternion": list(p.quaternion), "threshold": p.threshold,
                   "calibrated_precision": p.calibrated_precision} for p in result.poses],
        "rejected": [{"detection": r.detection, "obj_id": r.obj_id, "detected_obj_id": r.detected_obj_id,
                      "confidence": r.confidence, "reason": r.reason, "threshold": r.threshold,
                      "calibrated_precision": r.calibrated_precision} for r in result.rejected],
        "timings_ms": result.timings_ms,
        "model": result.model,
        "min_confidence": result.min_confidence,
        "min_precision": result.min_precision,
    }


async def _wait_disconnect(request: Request) -> None:
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


async def run_cancellable(request: Request, work: Awaitable[Any]) -> Any:
    """Await `work`, cancelling it (its queued RoIs are dropped) if the client disconnects first."""
    task = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(_wait_disconnect(request))
    try:
        await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        watcher.cancel()
    if task.done():
        return task.result()
    task.cancel()
    await asyncio.wait({task})  # let it unwind (queued RoIs leave the queue); nobody waits for its answer
    if not task.cancelled():
        task.exception()
    raise ClientGone()


def _openapi_request_body() -> dict[str, Any]:
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image", "request"],
                    "properties": {
                        "image": {"type": "string", "format": "binary", "description": "PNG or JPEG bytes"},
                        "request": {"$ref": "#/components/schemas/PoseRequestIn"},
                    },
                },
                "encoding": {"request": {"contentType": "application/json"}},
            },
            "application/json": {"schema": {"$ref": "#/components/schemas/PoseRequestJSON"}},
        },
    }


def _error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    text = {400: "invalid input", 401: "missing or wrong bearer token", 413: "body too large",
            500: "internal error", 503: "overloaded (Retry-After) or not ready", 504: "deadline exceeded"}
    return {s: {"model": ErrorResponse, "description": text[s]} for s in statuses}


POSE_ERRORS = (400, 401, 413, 500, 503, 504)


def create_rest_app(service: PoseService, settings: ServiceSettings, metrics: ServiceMetrics,
                    auth: TokenCheck) -> FastAPI:
    """The FastAPI application sharing `service` with the gRPC server."""
    app = FastAPI(title="PViT-6D pose service", version="1", docs_url=None, redoc_url=None,
                  openapi_url="/openapi.json",
                  description="6D object poses from an image, its camera intrinsics and 2D detections. "
                              "Units: pixels and millimetres; R row-major; quaternions w, x, y, z.")
    add_pages(app)  # /docs from packaged assets, /ui

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        message = {404: "no such route", 405: "method not allowed on this route"}.get(exc.status_code, str(exc.detail))
        return JSONResponse({"error": {"code": code, "message": message}}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(invalid("invalid_request", format_validation_errors(list(exc.errors()))))

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error in a REST route: %s", type(exc).__name__, exc_info=exc)
        return error_response(internal())

    async def answer(request: Request, render: bool) -> Response:
        started = time.monotonic()
        outcome, code = "ok", None
        try:
            auth.check(request.headers.get("authorization"))
            if not service.accepting:  # cheap refusal before the body is read
                raise service.not_ready_reason()
            deadline = parse_timeout(request.headers.get(TIMEOUT_HEADER), started)
            req = await parse_pose_request(request, settings, deadline)
            result = await run_cancellable(request, service.estimate(req, keep_image=render))
            if render:
                boxes = {o.obj_id: (o.box_min, o.extent) for o in service.engine.estimator.objects}
                png = await asyncio.get_running_loop().run_in_executor(
                    service.pool, render_png, result.image, result.cam_K, result.poses, boxes)
                return Response(png, media_type="image/png")
            return JSONResponse(poses_body(result))
        except ServiceError as exc:
            outcome, code = exc.kind.value, exc.code
            close = False
            if not getattr(request.state, "body_read", False):
                close = not await finish_body(request, DRAIN_FACTOR * settings.max_body_bytes)
            return error_response(exc, close=close)
        except ClientGone:
            outcome = "cancelled"
            return Response(status_code=499)
        except Exception:
            log.exception("unexpected error in POST %s", request.url.path)
            outcome, code = ErrorKind.INTERNAL.value, "internal"
            return error_response(internal())
        finally:
            metrics.observe_request("rest", outcome, time.monotonic() - started, code)

    @app.post("/v1/poses", response_model=PosesResponse, responses=_error_responses(*POSE_ERRORS),
              openapi_extra={"requestBody": _openapi_request_body()}, summary="Estimate the 6D poses of detections")
    async def estimate_poses(request: Request) -> Response:
        return await answer(request, render=False)

    @app.post("/v1/poses/render", responses={200: {"content": {"image/png": {}}, "description": "PNG overlay"},
                                             **_error_responses(*POSE_ERRORS)},
              response_class=Response, openapi_extra={"requestBody": _openapi_request_body()},
              summary="Estimate poses and draw them on the image (PNG)")
    async def render_poses(request: Request) -> Response:
        return await answer(request, render=True)

    def _require_model(request: Request) -> Any:
        auth.check(request.headers.get("authorization"))
        est = service.engine.estimator
        if est is None:
            raise service.not_ready_reason()
        return est

    @app.get("/v1/objects", response_model=ObjectsResponse, responses=_error_responses(401, 503),
             summary="The objects of the loaded model")
    async def objects(request: Request) -> JSONResponse:
        est = _require_model(request)
        return JSONResponse({"objects": [
            {"obj_id": o.obj_id, "name": o.name, "diameter": o.diameter, "extent": [float(v) for v in o.extent],
             "box_min": [float(v) for v in o.box_min], "symmetric": bool(o.symmetric)} for o in est.objects]})

    @app.get("/v1/model", response_model=ModelResponse, responses=_error_responses(401, 503),
             summary="The loaded model and the serving limits")
    async def model(request: Request) -> JSONResponse:
        est = _require_model(request)
        info = dict(est.model_info)
        default = service.thresholds.default if service.thresholds is not None else None
        info["serving"] = {"max_batch_rois": settings.max_batch_rois, "max_wait_ms": settings.max_wait_ms,
                           "max_queue_rois": settings.max_queue_rois,
                           "min_confidence": None if default is None else default.min_confidence,
                           "min_precision": None if default is None else default.min_precision,
                           "max_detections": settings.max_detections, "max_body_bytes": settings.max_body_bytes,
                           "max_image_pixels": settings.max_image_pixels}
        return JSONResponse(info)

    def _live() -> JSONResponse:
        if service.live:
            return JSONResponse({"status": "live"})
        return error_response(service.not_ready_reason())

    def _ready() -> JSONResponse:
        if service.ready:
            return JSONResponse({"status": "ready"})
        return error_response(service.not_ready_reason())

    health_doc = {"response_model": HealthResponse, "responses": {503: {"model": ErrorResponse}}}
    app.get("/healthz/live", summary="Liveness (false once the device worker is stuck)", **health_doc)(_live)
    app.get("/healthz/ready", summary="Readiness (true after warm-up, false while draining)", **health_doc)(_ready)
    app.get("/v2/health/live", summary="Liveness, KServe/Triton path", **health_doc)(_live)
    app.get("/v2/health/ready", summary="Readiness, KServe/Triton path", **health_doc)(_ready)

    @app.get("/metrics", response_class=Response, summary="Prometheus metrics",
             responses={200: {"content": {"text/plain": {}}}})
    async def prometheus() -> Response:
        return Response(metrics.render(), media_type=METRICS_CONTENT_TYPE)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model_cls in (PoseRequestIn, PoseRequestJSON):
                js = model_cls.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(js.pop("$defs", {}))
                components[model_cls.__name__] = js
            if auth.enabled:
                schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
                for path, ops in schema["paths"].items():
                    if path.startswith("/v1/"):
                        for op in ops.values():
                            op["security"] = [{"bearer": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
