"""The gRPC transport (grpc.aio): pvit6d.v1.PoseEstimation <-> PoseService, errors -> the gRPC table.

Methods are registered as generic handlers built from the compiled contract (pvit6d/grpc_stubs.py).
Requests arrive as raw bytes and are parsed here, so a malformed message is INVALID_ARGUMENT
(`invalid_message`) rather than the library's own INTERNAL. A failed call ends with the status of
the error table, a details message, and the stable code in trailing metadata `pvit6d-error-code`.

StreamPoses answers frames in the order sent, processing up to grpc_max_stream_frames_in_flight of
them at once; a bad frame is answered in-band (StreamPosesResponse.error) and the stream goes on.
Also served: grpc.health.v1 (service "" and "pvit6d.v1.PoseEstimation": SERVING once warmed up,
NOT_SERVING while loading, draining or stuck; service "liveness": NOT_SERVING once the device worker
is stuck) and server reflection, v1 and v1alpha (service/grpc_reflection.py). Auth (bearer token in
`authorization` metadata) covers PoseEstimation only.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc
import numpy as np
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from pvit6d.grpc_stubs import METHODS, SERVICE, Contract
from service.auth import TokenCheck
from service.domain import PoseRequest, PoseResult, build_request, camera_matrix
from service.errors import GRPC_CODE_METADATA_KEY, ErrorKind, ServiceError, internal, invalid
from service.grpc_reflection import enable_reflection
from service.metrics import ServiceMetrics
from service.pose_service import PoseService, cancelled_by_deadline
from service.render import render_png
from service.settings import ServiceSettings

log = logging.getLogger("pvit6d.service.grpc")
LIVENESS_SERVICE = "liveness"
PINHOLE_FIELDS = ("fx", "fy", "cx", "cy")


def server_options(settings: ServiceSettings) -> list[tuple[str, Any]]:
    """Channel arguments: message sizes, keepalive that accepts robot clients' pings, and the connection
    age after which clients are told (GOAWAY) to reconnect, so that long-lived connections rebalance
    when replicas are added."""
    age = [] if settings.grpc_max_connection_age_s <= 0 else [
        ("grpc.max_connection_age_ms", int(settings.grpc_max_connection_age_s * 1000)),
        ("grpc.max_connection_age_grace_ms", int(settings.grpc_max_connection_age_grace_s * 1000)),
    ]
    return age + [
        ("grpc.max_receive_message_length", settings.grpc_max_message_bytes),
        ("grpc.max_send_message_length", settings.grpc_max_message_bytes),
        ("grpc.keepalive_time_ms", int(settings.grpc_keepalive_time_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(settings.grpc_keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_ping_interval_without_data_ms", int(settings.grpc_min_ping_interval_s * 1000)),
        ("grpc.http2.min_recv_ping_interval_without_data_ms", int(settings.grpc_min_ping_interval_s * 1000)),
        ("grpc.so_reuseport", 0),
        # connections beyond this are closed at accept; streams beyond this wait in the client (SETTINGS)
        ("grpc.max_allowed_incoming_connections", settings.grpc_max_connections),
        ("grpc.max_concurrent_streams", settings.grpc_max_concurrent_streams),
        # off: a stream's unread frames are held to its 64 KiB window (with BDP probing, ~4 MiB per stream)
        ("grpc.http2.bdp_probe", int(settings.grpc_bdp_probe)),
        # 64 KiB of headers, so an oversized token reaches the auth check (UNAUTHENTICATED) instead of
        # gRPC's own 8 KiB limit (RESOURCE_EXHAUSTED)
        ("grpc.max_metadata_size", 64 * 1024),
    ]


def server_credentials(settings: ServiceSettings) -> grpc.ServerCredentials | None:
    """TLS (and mutual TLS with a client CA) from the settings; None for plaintext."""
    if settings.tls_cert is None or settings.tls_key is None:
        return None
    chain = settings.tls_cert.read_bytes()
    key = settings.tls_key.read_bytes()
    ca = settings.tls_client_ca.read_bytes() if settings.tls_client_ca is not None else None
    return grpc.ssl_server_credentials([(key, chain)], root_certificates=ca, require_client_auth=ca is not None)


def camera_from_message(camera: Any) -> np.ndarray:
    """Camera -> K (3, 3), with REST's rules: fx, fy, cx, cy (all four) or K; the deprecated `pinhole` too."""
    given = [camera.HasField(k) for k in PINHOLE_FIELDS]
    which = camera.WhichOneof("intrinsics")
    if any(given):
        if which is not None:
            raise invalid("invalid_request", f"camera: give either fx, fy, cx, cy or {which}, not both")
        if not all(given):
            raise invalid("invalid_request", "camera: give fx, fy, cx, cy (all four) or K")
        return camera_matrix(*(getattr(camera, k) for k in PINHOLE_FIELDS))
    if which == "pinhole":
        p = camera.pinhole
        return camera_matrix(p.fx, p.fy, p.cx, p.cy)
    if which == "K":
        return camera_matrix(K=list(camera.K.values))
    raise invalid("invalid_request", "camera: give fx, fy, cx, cy (all four) or K")


def parse_request(contract: Contract, raw: bytes, settings: ServiceSettings, deadline: float | None) -> PoseRequest:
    """EstimatePosesRequest bytes -> PoseRequest (same value checks and codes as REST)."""
    try:
        msg = contract.EstimatePosesRequest.FromString(raw)
    except (DecodeError, ValueError, RuntimeError) as exc:
        raise invalid("invalid_message", f"the request is not a valid EstimatePosesRequest: {exc}") from None
    if not msg.HasField("camera"):
        raise invalid("invalid_request", "camera is required (fx, fy, cx, cy or K)")
    K = camera_from_message(msg.camera)
    dets = [(d.obj_id, list(d.bbox), d.score if d.HasField("score") else None) for d in msg.detections]
    return build_request(msg.image, K, dets, max_detections=settings.max_detections,
                         min_confidence=msg.min_confidence if msg.HasField("min_confidence") else None,
                         image_id=msg.image_id or None, deadline=deadline, transport="grpc",
                         views=msg.views if msg.HasField("views") else None,
                         box_fit=msg.box_fit if msg.HasField("box_fit") else None,
                         min_precision=msg.min_precision if msg.HasField("min_precision") else None)


def _optional(**fields: Any) -> dict[str, Any]:
    """The fields that are not None (unset optional fields for the others)."""
    return {k: v for k, v in fields.items() if v is not None}


def result_message(contract: Contract, result: PoseResult) -> Any:
    """PoseResult -> EstimatePosesResponse."""
    c = contract
    model = {k: (v if v is not None else "") for k, v in result.model.items()}
    msg = c.EstimatePosesResponse(
        poses=[c.Pose(detection=p.detection, obj_id=p.obj_id, detected_obj_id=p.detected_obj_id,
                      confidence=p.confidence, detected_confidence=p.detected_confidence, R=p.R, t=p.t,
                      quaternion=p.quaternion, t_m=p.t_m, threshold=p.threshold,
                      **_optional(calibrated_precision=p.calibrated_precision)) for p in result.poses],
        rejected=[c.RejectedDetection(detection=r.detection, obj_id=r.obj_id, detected_obj_id=r.detected_obj_id,
                                      reason=r.reason, **_optional(confidence=r.confidence, threshold=r.threshold,
                                                                   calibrated_precision=r.calibrated_precision))
                  for r in result.rejected],
        timings_ms=result.timings_ms,
        model=c.ModelSummary(**{k: str(model.get(k, "")) for k in ("name", "variant", "precision", "weights_sha256")}),
        image_id=result.image_id or "",
        **_optional(min_confidence=result.min_confidence, min_precision=result.min_precision),
    )
    return msg


def _deadline(context: grpc.aio.ServicerContext) -> float | None:
    now = time.monotonic()  # read before time_remaining: never later than gRPC's own deadline
    remaining = context.time_remaining()
    return None if remaining is None else now + max(0.0, remaining)


def _cancelled_outcome(deadline: float | None) -> str:
    """The request-metric outcome of a call cancelled under us: gRPC also cancels a call at its deadline."""
    return ErrorKind.DEADLINE.value if cancelled_by_deadline(deadline) else "cancelled"


def _metadata(context: grpc.aio.ServicerContext, key: str) -> str | None:
    for k, v in context.invocation_metadata() or ():
        if k == key:
            return v if isinstance(v, str) else v.decode("latin-1")
    return None


class PoseEstimationServicer:
    """The PoseEstimation methods; shares the PoseService with REST."""

    def __init__(self, service: PoseService, settings: ServiceSettings, metrics: ServiceMetrics,
                 auth: TokenCheck, contract: Contract) -> None:
        self.service = service
        self.settings = settings
        self.metrics = metrics
        self.auth = auth
        self.contract = contract
        self.draining = asyncio.Event()

    async def _abort(self, context: grpc.aio.ServicerContext, err: ServiceError) -> None:
        await context.abort(err.grpc_status, err.message, trailing_metadata=((GRPC_CODE_METADATA_KEY, err.code),))

    async def _unary(self, raw: bytes, context: grpc.aio.ServicerContext,
                     answer: Callable[[PoseRequest], Awaitable[Any]]) -> Any:
        started = time.monotonic()
        outcome, code = "ok", None
        deadline = _deadline(context)
        try:
            self.auth.check(_metadata(context, "authorization"))
            if not self.service.accepting:
                raise self.service.not_ready_reason()
            req = parse_request(self.contract, raw, self.settings, deadline)
            return await answer(req)
        except ServiceError as exc:
            outcome, code = exc.kind.value, exc.code
            await self._abort(context, exc)
        except asyncio.CancelledError:
            outcome = _cancelled_outcome(deadline)
            raise
        except Exception:
            log.exception("unexpected error in a gRPC call")
            outcome, code = ErrorKind.INTERNAL.value, "internal"
            await self._abort(context, internal())
        finally:
            self.metrics.observe_request("grpc", outcome, time.monotonic() - started, code)

    async def estimate_poses(self, raw: bytes, context: grpc.aio.ServicerContext) -> Any:
        async def answer(req: PoseRequest) -> Any:
            return result_message(self.contract, await self.service.estimate(req))
        return await self._unary(raw, context, answer)

    async def render_poses(self, raw: bytes, context: grpc.aio.ServicerContext) -> Any:
        async def answer(req: PoseRequest) -> Any:
            result = await self.service.estimate(req, keep_image=True)
            boxes = {o.obj_id: (o.box_min, o.extent) for o in self.service.engine.estimator.objects}
            png = await asyncio.get_running_loop().run_in_executor(
                self.service.pool, render_png, result.image, result.cam_K, result.poses, boxes)
            return self.contract.RenderPosesResponse(png=png, result=result_message(self.contract, result))
        return await self._unary(raw, context, answer)

    async def list_objects(self, raw: bytes, context: grpc.aio.ServicerContext) -> Any:
        try:
            self.auth.check(_metadata(context, "authorization"))
            est = self.service.engine.estimator
            if est is None:
                raise self.service.not_ready_reason()
        except ServiceError as exc:
            await self._abort(context, exc)
        c = self.contract
        return c.ListObjectsResponse(objects=[
            c.ObjectInfo(obj_id=o.obj_id, name=o.name, diameter=o.diameter, extent=[float(v) for v in o.extent],
                         box_min=[float(v) for v in o.box_min], symmetric=bool(o.symmetric)) for o in est.objects])

    async def _frame(self, raw: bytes, deadline: float | None) -> Any:
        """One StreamPoses frame -> (result message | None, ServiceError | None)."""
        started = time.monotonic()
        outcome, code = "ok", None
        try:
            if not self.service.accepting:
                raise self.service.not_ready_reason()
            req = parse_request(self.contract, raw, self.settings, deadline)
            return result_message(self.contract, await self.service.estimate(req)), None
        except ServiceError as exc:
            outcome, code = exc.kind.value, exc.code
            return None, exc
        except asyncio.CancelledError:
            outcome = _cancelled_outcome(deadline)
            raise
        except Exception:
            log.exception("unexpected error in a StreamPoses frame")
            outcome, code = ErrorKind.INTERNAL.value, "internal"
            return None, internal()
        finally:
            self.metrics.observe_request("grpc", outcome, time.monotonic() - started, code)

    async def stream_poses(self, requests: AsyncIterator[bytes],
                           context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
        try:
            self.auth.check(_metadata(context, "authorization"))
        except ServiceError as exc:
            await self._abort(context, exc)
        deadline = _deadline(context)
        frames: asyncio.Queue[asyncio.Task[Any] | None] = asyncio.Queue(
            maxsize=self.settings.grpc_max_stream_frames_in_flight)

        async def read() -> None:
            try:
                async for raw in requests:
                    if self.draining.is_set():
                        break  # frames sent after the stop signal are not accepted
                    await frames.put(asyncio.ensure_future(self._frame(raw, deadline)))
            finally:
                await frames.put(None)

        reader = asyncio.ensure_future(read())
        drain = asyncio.ensure_future(self.draining.wait())
        sequence = 0
        try:
            while True:
                get = asyncio.ensure_future(frames.get())
                done, _ = await asyncio.wait({get, drain}, return_when=asyncio.FIRST_COMPLETED)
                if get not in done:  # draining: answer the frames already read, then end the stream
                    get.cancel()
                    reader.cancel()
                    while not frames.empty():
                        task = frames.get_nowait()
                        if task is not None:
                            yield self._stream_message(sequence, *(await task))
                            sequence += 1
                    return
                task = get.result()
                if task is None:
                    return
                yield self._stream_message(sequence, *(await task))
                sequence += 1
        finally:
            drain.cancel()
            reader.cancel()
            while not frames.empty():
                task = frames.get_nowait()
                if task is not None:
                    task.cancel()

    def _stream_message(self, sequence: int, result: Any, error: ServiceError | None) -> Any:
        c = self.contract
        sequence &= 0xFFFFFFFF  # uint32 in the contract: wraps after 2^32 frames
        if error is not None:
            return c.StreamPosesResponse(sequence=sequence, error=c.Error(code=error.code, message=error.message,
                                                                          status=error.grpc_status.name))
        return c.StreamPosesResponse(sequence=sequence, result=result)


def generic_handler(servicer: PoseEstimationServicer, contract: Contract) -> grpc.GenericRpcHandler:
    behaviours = {"EstimatePoses": servicer.estimate_poses, "StreamPoses": servicer.stream_poses,
                  "RenderPoses": servicer.render_poses, "ListObjects": servicer.list_objects}
    handlers = {}
    for name, (req_stream, resp_stream, _, resp_type) in METHODS.items():
        serialize = contract.messages[resp_type].SerializeToString
        if req_stream and resp_stream:
            handlers[name] = grpc.stream_stream_rpc_method_handler(behaviours[name], response_serializer=serialize)
        else:
            handlers[name] = grpc.unary_unary_rpc_method_handler(behaviours[name], response_serializer=serialize)
    return grpc.method_handlers_generic_handler(SERVICE, handlers)


class GrpcServer:
    """The grpc.aio server with PoseEstimation, health and reflection; created inside the running loop."""

    def __init__(self, service: PoseService, settings: ServiceSettings, metrics: ServiceMetrics,
                 auth: TokenCheck, contract: Contract) -> None:
        self.settings = settings
        self.service = service
        self.servicer = PoseEstimationServicer(service, settings, metrics, auth, contract)
        self.health = health.aio.HealthServicer()
        self.server = grpc.aio.server(options=server_options(settings))
        self.server.add_generic_rpc_handlers((generic_handler(self.servicer, contract),))
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        enable_reflection(self.server, (SERVICE, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name))
        address = f"{settings.host}:{settings.grpc_port}"
        creds = server_credentials(settings)
        self.port = (self.server.add_secure_port(address, creds) if creds is not None
                     else self.server.add_insecure_port(address))
        if self.port == 0:
            raise OSError(f"gRPC could not bind {address}")
        self._health_tasks: set[asyncio.Future[None]] = set()

    async def start(self) -> None:
        await self.server.start()
        await self.update_health()

    async def update_health(self) -> None:
        serving = health_pb2.HealthCheckResponse.SERVING
        not_serving = health_pb2.HealthCheckResponse.NOT_SERVING
        ready = serving if self.service.ready else not_serving
        await self.health.set("", ready)
        await self.health.set(SERVICE, ready)
        await self.health.set(LIVENESS_SERVICE, serving if self.service.live else not_serving)

    def schedule_health_update(self) -> None:
        """Called on the loop whenever readiness may have changed."""
        task = asyncio.ensure_future(self.update_health())
        self._health_tasks.add(task)  # the loop keeps only weak references to tasks
        task.add_done_callback(self._health_tasks.discard)

    async def stop(self, grace_s: float) -> None:
        """Refuse new calls, let the running ones finish (StreamPoses ends after its read frames)."""
        self.servicer.draining.set()
        await self.update_health()
        await self.server.stop(grace_s)
