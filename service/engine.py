"""The engine: one worker thread that owns the device and the model.

The worker loads the estimator (checkpoint -> device), warms it up, then runs jobs one at a time:
forward passes (`predict`) and, on CUDA, the crops (`prepare`, so the image is uploaded once and
its RoIs cropped on the device). On the CPU `prepare` is thread-safe and runs in the preprocessing
pool instead (`prepare_on_worker` is False).

A watchdog bounds every job: a job running longer than `watchdog_s` fails with EngineHung, the
engine's state becomes HUNG (not live, not ready) and stays so; the stuck thread is abandoned.
The estimator is injectable (`load` returns anything with the `Estimator` methods), so tests can
use a stub of fixed service time.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import enum
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol, TypeVar

log = logging.getLogger("pvit6d.service.engine")
T = TypeVar("T")


class Estimator(Protocol):
    """What the engine needs of pvit6d.inference.PoseEstimator (or of a test stub)."""

    device: Any
    objects: Any

    @property
    def model_info(self) -> dict[str, Any]: ...

    def prepare(self, image: Any, cam_K: Any, detections: Sequence[Any], views: int | None = None,
                box_fit: bool | None = None) -> tuple[list[Any], list[Any]]: ...

    def predict(self, rois: Sequence[Any]) -> list[Any]: ...

    def warmup(self, batch_sizes: Sequence[int] = ...) -> None: ...


class EngineState(str, enum.Enum):
    LOADING = "loading"
    READY = "ready"
    FAILED = "failed"  # the checkpoint could not be loaded or warmed up
    HUNG = "hung"  # a job outlived the watchdog
    STOPPED = "stopped"


class EngineHung(RuntimeError):
    """A job outlived the watchdog."""


class EngineNotRunning(RuntimeError):
    """A job was submitted while the engine was not ready."""


def limit_threads(torch_threads: int) -> int:
    """Set torch's intra-op threads (0: one per usable core) and one inter-op thread; returns the count."""
    import cv2
    import torch

    n = torch_threads or len(os.sched_getaffinity(0))
    torch.set_num_threads(n)
    # RuntimeError: already set (another server in this process) or parallel work has started
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
    cv2.setNumThreads(1)  # cv2 crops run in the preprocessing pool; no nested thread pools
    return n


class Engine:
    """One device worker. Create, `start()`, await `predict` / `prepare`, then `stop()`."""

    def __init__(self, load: Callable[[], Estimator], *, watchdog_s: float,
                 warmup_batch_sizes: Sequence[int] = (1, 8), torch_threads: int = 0,
                 on_state_change: Callable[[EngineState], None] | None = None) -> None:
        self._load = load
        self.watchdog_s = watchdog_s
        self._warmup_sizes = tuple(warmup_batch_sizes)
        self._torch_threads = torch_threads
        self._on_state_change = on_state_change
        self._jobs: queue.SimpleQueue[tuple[Callable[[], Any], concurrent.futures.Future[Any]] | None] = (
            queue.SimpleQueue())
        self._thread = threading.Thread(target=self._run, name="pvit6d-engine", daemon=True)
        self._state = EngineState.LOADING
        self._state_lock = threading.Lock()
        self.error: str | None = None
        self.estimator: Estimator | None = None
        self.rois_processed = 0  # RoIs that reached the device (predict calls), for tests and metrics
        self.batches_processed = 0
        self.loaded = threading.Event()  # set once loading ended, successfully or not

    # -- state --------------------------------------------------------------------------------
    @property
    def state(self) -> EngineState:
        return self._state

    def _set_state(self, state: EngineState, error: str | None = None) -> None:
        with self._state_lock:
            if self._state in (EngineState.HUNG, EngineState.STOPPED) and state != EngineState.STOPPED:
                return  # terminal
            self._state = state
            if error is not None:
                self.error = error
        if self._on_state_change is not None:
            self._on_state_change(state)

    @property
    def ready(self) -> bool:
        return self._state == EngineState.READY

    @property
    def live(self) -> bool:
        return self._state != EngineState.HUNG

    @property
    def prepare_on_worker(self) -> bool:
        """True on CUDA: crops are made on the device, so on this thread."""
        est = self.estimator
        return est is not None and getattr(getattr(est, "device", None), "type", "cpu") == "cuda"

    # -- worker -------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        try:
            threads = limit_threads(self._torch_threads)
            t0 = time.monotonic()
            est = self._load()
            log.info("model loaded in %.1f s (%s); warming up with batches %s on %d threads",
                     time.monotonic() - t0, _describe_model(est), list(self._warmup_sizes), threads)
            t0 = time.monotonic()
            est.warmup(self._warmup_sizes)
            self.estimator = est
            log.info("warm-up done in %.1f s; ready", time.monotonic() - t0)
        except Exception as exc:  # a bad checkpoint must keep the service not ready, with a clear line
            log.error("the model could not be loaded, the service stays not ready: %s: %s",
                      type(exc).__name__, exc)
            self._set_state(EngineState.FAILED, f"{type(exc).__name__}: {exc}")
            self.loaded.set()
            self._drain_jobs()
            return
        self.loaded.set()
        self._set_state(EngineState.READY)
        while True:
            item = self._jobs.get()
            if item is None:
                break
            fn, fut = item
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn())
            except BaseException as exc:  # handed to the awaiting request, never lost
                fut.set_exception(exc)
        self._drain_jobs()

    def _drain_jobs(self) -> None:
        while True:
            try:
                item = self._jobs.get_nowait()
            except queue.Empty:
                return
            if item is not None and item[1].set_running_or_notify_cancel():
                item[1].set_exception(EngineNotRunning(f"engine is {self._state.value}"))

    async def _submit(self, fn: Callable[[], T]) -> T:
        if self._state != EngineState.READY:
            raise EngineNotRunning(f"engine is {self._state.value}")
        fut: concurrent.futures.Future[T] = concurrent.futures.Future()
        self._jobs.put((fn, fut))
        wrapped = asyncio.wrap_future(fut)
        try:
            return await asyncio.wait_for(asyncio.shield(wrapped), timeout=self.watchdog_s)
        except TimeoutError:
            if not fut.done():
                log.error("a job on the device worker ran over the %.1f s watchdog; marking the service "
                          "not live", self.watchdog_s)
                self._set_state(EngineState.HUNG, f"a job ran over the {self.watchdog_s} s watchdog")
                raise EngineHung(f"the device worker did not answer within {self.watchdog_s} s") from None
            return fut.result()

    async def predict(self, rois: Sequence[Any]) -> list[Any]:
        """One forward pass over `rois` on the worker (bounded by the watchdog)."""
        est = self.estimator
        assert est is not None

        def run() -> list[Any]:
            self.rois_processed += len(rois)
            self.batches_processed += 1
            return est.predict(rois)

        return await self._submit(run)

    async def prepare(self, image: Any, cam_K: Any, detections: Sequence[Any], views: int | None = None,
                      box_fit: bool | None = None) -> tuple[list[Any], list[Any]]:
        """Crop on the worker (CUDA); raises what the estimator's prepare raises."""
        est = self.estimator
        assert est is not None
        return await self._submit(lambda: est.prepare(image, cam_K, detections, views=views, box_fit=box_fit))

    def stop(self, timeout: float = 5.0) -> None:
        """Finish the queued jobs, end the worker, wait up to `timeout` s for it."""
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join(timeout)
        self._set_state(EngineState.STOPPED)


def _describe_model(est: Any) -> str:
    try:
        info = est.model_info
        return f"{info.get('name')} {info.get('variant')} on {info.get('device')} {info.get('precision')}"
    except Exception:  # a stub without model_info
        return type(est).__name__
