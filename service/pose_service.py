"""PoseService: the one entry both transports call. PoseRequest -> PoseResult or ServiceError.

Per request: admission (queue capacity in crops, detections x views, reserved at once, or overload),
decode (header checks, then PNG/JPEG -> RGB, in the preprocessing pool), preprocess (validation and
RoI crops; on the worker for CUDA), queue + inference (the batcher), postprocess (threshold,
metrics). The stage times partition the request's time here and come back in `timings_ms`.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from pvit6d.inference import InvalidInputError, PoseEstimate, Rejection
from service.batcher import Batcher, RoIResult, deadline_exceeded
from service.domain import STAGES, AcceptedPose, PoseRequest, PoseResult, RejectedDetection
from service.engine import Engine, EngineState
from service.errors import ErrorKind, ServiceError, internal
from service.image_decode import decode_image
from service.metrics import ServiceMetrics
from service.settings import ServiceSettings
from service.thresholds import RequestThresholds, ThresholdPolicy

log = logging.getLogger("pvit6d.service")

# A caller cancelled this close to (or after) its deadline was cancelled by the deadline (gRPC cancels a
# call when its deadline passes, racing the service's own timeout): its RoIs count as expired (seconds).
DEADLINE_SLACK_S = 0.05


def cancelled_by_deadline(deadline: float | None) -> bool:
    """Whether a cancellation now is the deadline's (deadline: time.monotonic() seconds, None: none)."""
    return deadline is not None and time.monotonic() >= deadline - DEADLINE_SLACK_S


class PoseService:
    """Shared by REST and gRPC; lives on the event loop."""

    def __init__(self, settings: ServiceSettings, engine: Engine, batcher: Batcher, metrics: ServiceMetrics,
                 pool: ThreadPoolExecutor) -> None:
        self.settings = settings
        self.engine = engine
        self.batcher = batcher
        self.metrics = metrics
        self.pool = pool
        self.draining = False
        self.inflight = 0
        self._idle = asyncio.Event()
        self._idle.set()
        self._listeners: list[Callable[[], None]] = []
        self.thresholds: ThresholdPolicy | None = None  # set by the model load (service/app.py), before ready

    # -- health -------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """Accepting pose requests: warmed up, not draining, not hung."""
        return self.engine.ready and not self.draining

    @property
    def live(self) -> bool:
        return self.engine.live

    @property
    def accepting(self) -> bool:
        """Pose requests are answered (also while draining: requests already on a connection finish)."""
        return self.engine.ready and self.engine.live

    def not_ready_reason(self) -> ServiceError:
        state = self.engine.state
        if not self.engine.live:
            return ServiceError(ErrorKind.UNAVAILABLE, "engine_hung",
                                f"the device worker is stuck ({self.engine.error}); the service needs a restart")
        if self.draining:
            return ServiceError(ErrorKind.UNAVAILABLE, "shutting_down", "the service is shutting down")
        if state == EngineState.FAILED:
            return ServiceError(ErrorKind.UNAVAILABLE, "not_ready",
                                "the model could not be loaded; the server log says why")
        if state == EngineState.STOPPED:
            return ServiceError(ErrorKind.UNAVAILABLE, "shutting_down", "the service has stopped")
        return ServiceError(ErrorKind.UNAVAILABLE, "not_ready", "the model is loading or warming up")

    def add_listener(self, fn: Callable[[], None]) -> None:
        """Called (on the loop) whenever readiness or liveness may have changed."""
        self._listeners.append(fn)

    def notify(self) -> None:
        self.metrics.ready.set(1 if self.ready else 0)
        self.metrics.live.set(1 if self.live else 0)
        for fn in self._listeners:
            try:
                fn()
            except Exception:
                log.exception("health listener failed")

    def begin_drain(self) -> None:
        """Readiness false at once; requests already accepted are still answered."""
        self.draining = True
        self.notify()

    async def wait_idle(self) -> None:
        await self._idle.wait()

    @property
    def model_summary(self) -> dict[str, Any]:
        info = self.engine.estimator.model_info if self.engine.estimator is not None else {}
        return {k: info.get(k) for k in ("name", "variant", "precision", "weights_sha256")}

    # -- the request path ---------------------------------------------------------------------
    async def estimate(self, req: PoseRequest, keep_image: bool = False) -> PoseResult:
        """Answer one request; raises ServiceError. Cancelling the caller drops its queued RoIs."""
        views = self.settings.views if req.views is None else req.views
        crops = len(req.detections) * views
        if crops > self.settings.max_queue_rois:  # could never be admitted, however idle the server
            raise ServiceError(ErrorKind.INVALID_INPUT, "too_many_crops",
                               f"{len(req.detections)} detections at {views} views are {crops} crops; this server "
                               f"queues at most {self.settings.max_queue_rois} (PVIT6D_MAX_QUEUE_ROIS): send fewer "
                               f"detections or fewer views")
        if not self.accepting:
            raise self.not_ready_reason()
        if req.deadline is not None and req.deadline <= time.monotonic():
            raise deadline_exceeded("the request's deadline had passed on arrival")
        assert self.thresholds is not None  # resolved before the engine turned ready
        thresholds = self.thresholds.for_request(req.min_confidence, req.min_precision)
        reservation = self.batcher.reserve(crops)
        self.inflight += 1
        self._idle.clear()
        self.metrics.inflight_requests.inc()
        try:
            return await self._estimate(req, reservation, views, keep_image, thresholds)
        except (ServiceError, asyncio.CancelledError):
            raise
        except Exception:
            log.exception("unexpected error while answering a pose request")
            raise internal() from None
        finally:
            reservation.release()
            self.inflight -= 1
            self.metrics.inflight_requests.dec()
            if self.inflight == 0:
                self._idle.set()

    async def _estimate(self, req: PoseRequest, reservation: Any, views: int, keep_image: bool,
                        thresholds: RequestThresholds) -> PoseResult:
        loop = asyncio.get_running_loop()
        t0 = time.monotonic()
        image = await self._with_deadline(loop.run_in_executor(self.pool, decode_image, req.image,
                                                               self.settings.max_image_pixels), req.deadline)
        t1 = time.monotonic()
        try:
            if self.engine.prepare_on_worker:
                rois, rejections = await self._with_deadline(
                    self.engine.prepare(image, req.cam_K, req.detections, req.views, req.box_fit), req.deadline)
            else:
                prepare = functools.partial(self.engine.estimator.prepare, image, req.cam_K, req.detections,
                                            views=req.views, box_fit=req.box_fit)
                rois, rejections = await self._with_deadline(loop.run_in_executor(self.pool, prepare), req.deadline)
        except InvalidInputError as exc:
            raise ServiceError(ErrorKind.INVALID_INPUT, exc.code, str(exc)) from None
        t2 = time.monotonic()
        results = await self._run_rois(rois, req.deadline, reservation, views)
        t4 = time.monotonic()
        first_batch = min((r.batch_started for r in results), default=t2)
        t3 = min(max(first_batch, t2), t4)
        poses, rejected = self._postprocess([r.estimate for r in results], rejections, thresholds)
        t5 = time.monotonic()
        durations = dict(zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True))
        for stage, seconds in durations.items():
            self.metrics.stage_duration.labels(stage).observe(seconds)
        timings = {k: round(v * 1000.0, 3) for k, v in durations.items()}
        timings["total"] = round((t5 - t0) * 1000.0, 3)
        return PoseResult(poses=poses, rejected=rejected, timings_ms=timings, model=self.model_summary,
                          min_confidence=thresholds.min_confidence, min_precision=thresholds.min_precision,
                          image_id=req.image_id,
                          image=image if keep_image else None, cam_K=np.asarray(req.cam_K, np.float64))

    @staticmethod
    async def _with_deadline(aw: Any, deadline: float | None) -> Any:
        if deadline is None:
            return await aw
        try:
            return await asyncio.wait_for(aw, timeout=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise deadline_exceeded() from None

    async def _run_rois(self, rois: list[Any], deadline: float | None, reservation: Any,
                        views: int) -> list[RoIResult]:
        if not rois:
            reservation.release()
            return []
        futures = self.batcher.submit(rois, deadline, reservation, crops_per_roi=views)
        try:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            _, pending = await asyncio.wait(futures, timeout=timeout, return_when=asyncio.FIRST_EXCEPTION)
        except asyncio.CancelledError:
            if cancelled_by_deadline(deadline):
                self.batcher.expire(futures)
            else:
                for f in futures:
                    f.cancel()  # queued RoIs leave the queue and never reach the device
            raise
        failed = next((f for f in futures if f.done() and not f.cancelled() and f.exception() is not None), None)
        if failed is not None:
            for f in pending:
                f.cancel()
            raise failed.exception()  # type: ignore[misc]
        if pending:
            self.batcher.expire(list(pending))
            raise deadline_exceeded()
        return [f.result() for f in futures]

    def _postprocess(self, estimates: list[PoseEstimate], rejections: list[Rejection],
                     thresholds: RequestThresholds) -> tuple[list[AcceptedPose], list[RejectedDetection]]:
        """Judge each pose by its threshold (that of its refined object); count the outcomes."""
        poses: list[AcceptedPose] = []
        rejected = [RejectedDetection(r.detection, r.obj_id, r.obj_id, r.reason) for r in rejections]
        for r in rejections:
            self.metrics.detections_rejected.labels(r.reason).inc()
        for est in estimates:
            values = np.concatenate([np.ravel(est.R), np.ravel(est.t), np.ravel(est.quaternion), [est.confidence]])
            if not np.all(np.isfinite(values)):
                log.error("the model produced a non-finite pose for detection %d", est.detection)
                raise internal("inference_failed", "the model produced a non-finite pose")
            conf = float(est.confidence)
            label = str(est.obj_id)
            self.metrics.pose_confidence.labels(label).observe(conf)
            threshold = thresholds.for_object(int(est.obj_id))
            reason = threshold.judge(conf)
            self.metrics.count_pose(label, reason or "accepted", threshold.precision)
            if reason is None:
                poses.append(AcceptedPose(
                    detection=int(est.detection), obj_id=int(est.obj_id), detected_obj_id=int(est.detected_obj_id),
                    confidence=conf, detected_confidence=float(est.detected_confidence),
                    R=tuple(float(v) for v in np.asarray(est.R, np.float64).reshape(9)),
                    t=tuple(float(v) for v in np.asarray(est.t, np.float64).reshape(3)),
                    quaternion=tuple(float(v) for v in np.asarray(est.quaternion, np.float64).reshape(4)),
                    threshold=threshold.value, calibrated_precision=threshold.precision))
            else:
                rejected.append(RejectedDetection(int(est.detection), int(est.obj_id), int(est.detected_obj_id),
                                                  reason, conf, threshold.value, threshold.precision))
        poses.sort(key=lambda p: p.detection)
        rejected.sort(key=lambda r: r.detection)
        return poses, rejected
