"""RoI-level dynamic batching in front of the engine.

The unit of work is the RoI: one request's RoIs may share a forward pass with other requests' RoIs
or be split across passes. The unit of capacity is the crop: a RoI of a request at V test-time views
(pvit6d/geometry/crop_views.py) is V crops in the forward pass, so it counts V against both bounds.
One asyncio task forms batches: it waits until `max_batch_rois` crops are queued or the oldest queued
RoI has waited `max_wait_ms`, takes RoIs oldest first while their crops fit in `max_batch_rois` (a
first RoI always goes, also one larger than the bound), drops the ones whose deadline has passed
(they never reach the device), runs the batch on the engine and resolves one future per RoI. While
a batch runs, the next one fills up.

Admission is bounded: `reserve(crops)` counts a request's crops against `max_queue_rois` from the
moment it is accepted (before its image is decoded) until they are on the device, and raises an
overload error at once when they do not fit. A failing batch fails only its own RoIs; the task goes on.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from service.engine import Engine, EngineHung, EngineNotRunning
from service.errors import ErrorKind, ServiceError, internal
from service.metrics import ServiceMetrics

log = logging.getLogger("pvit6d.service.batcher")


@dataclass(frozen=True)
class RoIResult:
    """The estimate of one RoI and when its batch ran (time.monotonic() seconds)."""

    estimate: Any
    batch_started: float
    batch_finished: float
    batch_size: int


@dataclass(eq=False)
class _Queued:
    roi: Any
    future: asyncio.Future[RoIResult]
    deadline: float | None
    enqueued_at: float
    crops: int = 1  # its views: what it counts against max_batch_rois and max_queue_rois
    live: bool = True  # False once taken into a batch, expired or cancelled

    @property
    def waiting(self) -> bool:
        """Still to be batched: live and its future unresolved. A future cancelled or expired just now
        is done before its done-callback (_on_done, scheduled by the loop) marks the entry not live."""
        return self.live and not self.future.done()


@dataclass(eq=False)
class Reservation:
    """Queue capacity (crops) held by one request; released when its RoIs are queued or it fails."""

    batcher: Batcher
    crops: int
    released: bool = field(default=False)

    def release(self) -> None:
        if not self.released:
            self.released = True
            self.batcher._release(self.crops)


def overloaded(retry_after_s: int, message: str) -> ServiceError:
    return ServiceError(ErrorKind.OVERLOADED, "overloaded", message, retry_after_s=retry_after_s)


def deadline_exceeded(message: str = "the request's deadline passed before its poses were computed") -> ServiceError:
    return ServiceError(ErrorKind.DEADLINE, "deadline_exceeded", message)


class Batcher:
    """Collects RoIs of concurrent requests into batches for one Engine."""

    def __init__(self, engine: Engine, metrics: ServiceMetrics, *, max_batch_rois: int, max_wait_ms: float,
                 max_queue_rois: int, retry_after_s: int = 1) -> None:
        self.engine = engine
        self.metrics = metrics
        self.max_batch_rois = max_batch_rois
        self.max_wait_s = max_wait_ms / 1000.0
        self.max_queue_rois = max_queue_rois
        self.retry_after_s = retry_after_s
        self._queue: collections.deque[_Queued] = collections.deque()
        self._queued = 0  # crops of the live entries in _queue
        self._reserved = 0  # admitted crops not yet queued
        self._wakeup = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._closed = False
        self._failed: ServiceError | None = None  # set when the engine is hung: everything fails fast
        self.expired = 0
        self.cancelled = 0

    # -- admission ----------------------------------------------------------------------------
    @property
    def load(self) -> int:
        """Crops counted against max_queue_rois (reserved + queued)."""
        return self._reserved + self._queued

    @property
    def queued(self) -> int:
        """Crops waiting in the queue for a batch (admitted requests still being decoded are not counted)."""
        return self._queued

    def _update_gauge(self) -> None:
        self.metrics.queue_rois.set(self.load)

    def reserve(self, crops: int) -> Reservation:
        """Hold capacity for `crops` crops (detections x views) or raise the overload error (503 /
        RESOURCE_EXHAUSTED) at once."""
        if self._failed is not None:
            raise self._failed
        if self.load + crops > self.max_queue_rois:
            raise overloaded(self.retry_after_s, f"the queue is full ({self.load} of {self.max_queue_rois} crops); "
                                                 f"retry after {self.retry_after_s} s")
        self._reserved += crops
        self._update_gauge()
        return Reservation(self, crops)

    def _release(self, crops: int) -> None:
        self._reserved -= crops
        self._update_gauge()

    def submit(self, rois: Sequence[Any], deadline: float | None, reservation: Reservation,
               crops_per_roi: int = 1) -> list[asyncio.Future[RoIResult]]:
        """Queue RoIs of `crops_per_roi` crops each (covered by `reservation`, which is released); one
        future per RoI, in order."""
        if crops_per_roi < 1:
            raise ValueError(f"crops_per_roi must be >= 1, got {crops_per_roi}")
        if len(rois) * crops_per_roi > reservation.crops:
            raise ValueError(f"{len(rois)} RoIs of {crops_per_roi} crops submitted under a reservation of "
                             f"{reservation.crops} crops")
        reservation.release()
        if self._failed is not None:
            raise self._failed
        if self._closed:
            raise ServiceError(ErrorKind.UNAVAILABLE, "shutting_down", "the service is shutting down")
        loop = asyncio.get_running_loop()
        now = time.monotonic()
        futures = []
        for roi in rois:
            fut: asyncio.Future[RoIResult] = loop.create_future()
            entry = _Queued(roi, fut, deadline, now, crops_per_roi)
            fut.add_done_callback(lambda f, e=entry: self._on_done(e, f))
            self._queue.append(entry)
            futures.append(fut)
        self._queued += len(rois) * crops_per_roi
        self._update_gauge()
        self._wakeup.set()
        return futures

    def _on_done(self, entry: _Queued, fut: asyncio.Future[RoIResult]) -> None:
        """A future resolved while its RoI was still queued: the client went away or its deadline passed."""
        if not entry.live:
            return
        entry.live = False
        self._queued -= entry.crops
        self._update_gauge()
        if fut.cancelled():
            self.cancelled += 1
            self.metrics.rois_cancelled.inc()
        else:
            self.expired += 1
            self.metrics.rois_expired.inc()
        self._wakeup.set()

    def expire(self, futures: Sequence[asyncio.Future[RoIResult]]) -> None:
        """Fail the still-pending futures of a request whose deadline passed (queued RoIs leave the queue)."""
        for fut in futures:
            if not fut.done():
                fut.set_exception(deadline_exceeded())
                fut.exception()  # retrieved here: the request answers with one error, not one per RoI

    # -- batching task -------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="pvit6d-batcher")

    async def close(self) -> None:
        """Stop after the queued RoIs are processed."""
        self._closed = True
        self._wakeup.set()
        if self._task is not None:
            await self._task

    def _oldest(self) -> _Queued | None:
        while self._queue and not self._queue[0].waiting:
            self._queue.popleft()
        return self._queue[0] if self._queue else None

    async def _run(self) -> None:
        while True:
            oldest = self._oldest()
            if oldest is None:
                if self._closed:
                    return
                self._wakeup.clear()
                await self._wakeup.wait()
                continue
            wait = oldest.enqueued_at + self.max_wait_s - time.monotonic()
            if self._queued < self.max_batch_rois and wait > 0 and not self._closed:
                self._wakeup.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wakeup.wait(), timeout=wait)
                continue
            batch = self._take()
            if batch:
                await self._execute(batch)

    def _take(self) -> list[_Queued]:
        """Live entries oldest first while their crops fit in max_batch_rois (the first always goes);
        expired ones are failed, not taken."""
        now = time.monotonic()
        batch: list[_Queued] = []
        crops = 0
        while self._queue:
            entry = self._queue[0]
            if not entry.waiting:  # resolved (cancelled, expired): its _on_done does the accounting
                self._queue.popleft()
                continue
            if entry.deadline is not None and entry.deadline <= now:
                self._queue.popleft()
                entry.future.set_exception(deadline_exceeded())  # _on_done counts it and frees its crops
                entry.future.exception()
                continue
            if batch and crops + entry.crops > self.max_batch_rois:
                break
            self._queue.popleft()
            entry.live = False
            self._queued -= entry.crops
            crops += entry.crops
            batch.append(entry)
        self._update_gauge()
        return batch

    async def _execute(self, batch: list[_Queued]) -> None:
        started = time.monotonic()
        self.metrics.batch_size.observe(len(batch))
        self.metrics.batch_crops.observe(sum(e.crops for e in batch))
        self.metrics.engine_rois.inc(len(batch))
        try:
            results = await self.engine.predict([e.roi for e in batch])
            _check_results(batch, results)
        except EngineHung as exc:
            self.metrics.batch_failures.labels("watchdog").inc()
            self._fail(batch, internal("inference_timeout", f"the model did not finish this request's batch "
                                                            f"within {self.engine.watchdog_s} s"))
            self._fail_everything(ServiceError(ErrorKind.UNAVAILABLE, "engine_hung",
                                               f"the device worker is stuck ({exc}); the service needs a restart"))
            return
        except EngineNotRunning as exc:
            self._fail(batch, ServiceError(ErrorKind.UNAVAILABLE, "not_ready", f"the model is not running ({exc})"))
            return
        except Exception:
            log.exception("a batch of %d RoIs failed; failing only its requests", len(batch))
            self.metrics.batch_failures.labels("exception").inc()
            self._fail(batch, internal("inference_failed", "the model failed on the batch holding this "
                                                           "request's detections; the server log has the details"))
            return
        finished = time.monotonic()
        self.metrics.batch_duration.observe(finished - started)
        for entry, est in zip(batch, results, strict=True):
            if not entry.future.done():
                entry.future.set_result(RoIResult(est, started, finished, len(batch)))

    @staticmethod
    def _fail(batch: Sequence[_Queued], error: ServiceError) -> None:
        for entry in batch:
            if not entry.future.done():
                entry.future.set_exception(error)
                entry.future.exception()

    def _fail_everything(self, error: ServiceError) -> None:
        """The engine is hung: fail every queued RoI and refuse new ones."""
        self._failed = error
        queued = [e for e in self._queue if e.live]
        for e in queued:
            e.live = False
        self._queue.clear()
        self._queued = 0
        self._update_gauge()
        self._fail(queued, error)


def _check_results(batch: Sequence[_Queued], results: Sequence[Any]) -> None:
    """One result per RoI, in order (the estimator's contract); anything else fails the batch."""
    if len(results) != len(batch):
        raise RuntimeError(f"the estimator returned {len(results)} results for {len(batch)} RoIs")
    for k, (entry, est) in enumerate(zip(batch, results, strict=True)):
        want = getattr(entry.roi, "detection", None)
        got = getattr(est, "detection", None)
        if want != got:
            raise RuntimeError(f"result {k} is for detection {got}, expected {want}")
