"""The server process: one asyncio loop running uvicorn (FastAPI) and grpc.aio, sharing one
PoseService, one Batcher and one Engine.

`ServiceApp.start()` (inside the running loop) builds everything, binds both ports and returns; the
engine loads and warms the model in its thread meanwhile, and readiness turns true when it is done.
`ServiceApp.stop()` is the graceful stop: readiness false at once, both listeners stop accepting,
every accepted request is answered (bounded by drain_timeout_s), then the batcher and the engine
end. `run(settings)` is what `python -m service` and `pvit6d serve` call: it wires SIGTERM/SIGINT
to `stop()` (a second signal skips the wait) and returns the exit code.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
import socket
import ssl
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import uvicorn

from pvit6d.grpc_stubs import load_contract
from service.auth import TokenCheck
from service.batcher import Batcher
from service.engine import Engine, EngineState, Estimator
from service.grpc_server import GrpcServer
from service.http_protocol import HttpLimits, limited_protocol
from service.metrics import ServiceMetrics
from service.open_files import HEADROOM, raise_open_file_limit
from service.pose_service import PoseService
from service.rest import create_rest_app
from service.settings import ServiceSettings
from service.thresholds import ThresholdPolicy

log = logging.getLogger("pvit6d.service")


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: the app owns SIGTERM/SIGINT."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


def estimator_loader(settings: ServiceSettings) -> Callable[[], Estimator]:
    """The default engine load: the checkpoint (or the bundled default model) on the settings' device."""

    def load() -> Estimator:
        from pvit6d.geometry.box_fit import DEFAULT_BOX_FIT
        from pvit6d.geometry.crop_views import CropViews
        from pvit6d.inference import PoseEstimator

        return PoseEstimator.from_checkpoint(settings.checkpoint, device=settings.device,
                                             precision=settings.precision,
                                             box_fit=DEFAULT_BOX_FIT if settings.box_fit else None,
                                             views=CropViews(settings.views))

    return load


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto IPPROTO_TCP (not 0): asyncio sets TCP_NODELAY only on sockets that say so, and without it
    # Nagle's algorithm holds each response's body behind its headers for a delayed ACK (~40 ms)
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot bind the REST port {host}:{port}: {exc.strerror}") from None
    sock.listen(2048)
    sock.setblocking(False)
    return sock


class ServiceApp:
    """Everything of one server. `load` replaces the estimator loader (tests: stubs, gated warm-ups)."""

    def __init__(self, settings: ServiceSettings, load: Callable[[], Estimator] | None = None) -> None:
        self.settings = settings
        self._load = load or estimator_loader(settings)
        self.metrics = ServiceMetrics()
        self.engine: Engine | None = None
        self.batcher: Batcher | None = None
        self.service: PoseService | None = None
        self.grpc: GrpcServer | None = None
        self.http: _Uvicorn | None = None
        self._http_task: asyncio.Task[None] | None = None
        self._sock: socket.socket | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._stopping: asyncio.Task[None] | None = None
        self._force_task: asyncio.Future[None] | None = None
        self.stopped = asyncio.Event()
        self.http_port = 0
        self.grpc_port = 0

    async def start(self) -> None:
        """Build and bind everything in the running loop; the model loads in the engine thread."""
        s = self.settings
        loop = asyncio.get_running_loop()
        contract = load_contract()
        auth = TokenCheck(s.api_token.get_secret_value() if s.api_token is not None else None)
        self._pool = ThreadPoolExecutor(max_workers=s.preprocess_workers, thread_name_prefix="pvit6d-pre")

        def on_state(state: EngineState) -> None:  # engine thread -> loop
            loop.call_soon_threadsafe(self._on_engine_state, state)

        self.engine = Engine(self._load_with_thresholds, watchdog_s=s.watchdog_s,
                             warmup_batch_sizes=s.warmup_batch_sizes, torch_threads=s.torch_threads,
                             on_state_change=on_state)
        self.batcher = Batcher(self.engine, self.metrics, max_batch_rois=s.max_batch_rois,
                               max_wait_ms=s.max_wait_ms, max_queue_rois=s.max_queue_rois,
                               retry_after_s=s.retry_after_s)
        self.service = PoseService(s, self.engine, self.batcher, self.metrics, self._pool)
        self.grpc = GrpcServer(self.service, s, self.metrics, auth, contract)
        self.grpc_port = self.grpc.port
        self.service.add_listener(self.grpc.schedule_health_update)
        needed = s.max_connections + s.grpc_max_connections + HEADROOM
        if (open_files := raise_open_file_limit(needed)) < needed:
            log.warning("the open-file limit is %d, below the %d the connection caps need (PVIT6D_MAX_CONNECTIONS + "
                        "PVIT6D_GRPC_MAX_CONNECTIONS + %d): past it no connection is accepted", open_files, needed,
                        HEADROOM)
        self._sock = _bind(s.host, s.http_port)
        self.http_port = self._sock.getsockname()[1]
        rest_app = create_rest_app(self.service, s, self.metrics, auth)
        ssl_kwargs: dict[str, Any] = {}
        if s.http_tls:
            ssl_kwargs = {"ssl_certfile": str(s.tls_cert), "ssl_keyfile": str(s.tls_key),
                          "ssl_cert_reqs": ssl.CERT_NONE}
        config = uvicorn.Config(rest_app, lifespan="off", log_level=s.log_level, access_log=s.access_log,
                                timeout_graceful_shutdown=max(1, int(s.drain_timeout_s)), server_header=False,
                                timeout_keep_alive=30, log_config=None, ws="none",
                                http=limited_protocol(HttpLimits.from_settings(s)), **ssl_kwargs)
        self.http = _Uvicorn(config)
        self.batcher.start()
        self.engine.start()
        await self.grpc.start()
        self._http_task = loop.create_task(self.http.serve(sockets=[self._sock]), name="pvit6d-http")
        while not self.http.started:
            if self._http_task.done():
                self._http_task.result()  # raises the start-up error
                raise RuntimeError("the REST server ended during start-up")
            await asyncio.sleep(0.01)
        self.service.notify()
        log.info("listening: REST on %s:%d%s, gRPC on %s:%d%s; the model is loading", s.host, self.http_port,
                 " (TLS)" if s.http_tls else "", s.host, self.grpc_port,
                 " (mutual TLS)" if s.tls_client_ca else " (TLS)" if s.tls else "")

    def _load_with_thresholds(self) -> Estimator:
        """The engine's load (its thread): the estimator, and the thresholds its poses are judged by, resolved
        from PVIT6D_MIN_CONFIDENCE / PVIT6D_MIN_PRECISION and the model's calibration; settings the model
        cannot honour fail the load (ThresholdSettingsError: the service stays not ready, one log line)."""
        est = self._load()
        policy = ThresholdPolicy.resolve(self.settings.min_confidence, self.settings.min_precision,
                                         getattr(est, "calibration", None))
        assert self.service is not None
        self.service.thresholds = policy
        return est

    def _on_engine_state(self, state: EngineState) -> None:
        if self.service is None:
            return
        if state == EngineState.READY and self.engine is not None and self.engine.estimator is not None:
            est = self.engine.estimator
            self.metrics.set_model(est.model_info, est.objects.ids)
            self.metrics.set_calibration(getattr(est, "calibration", None), est.objects.ids)
            # everything loaded so far (torch, the model, the servers) lives as long as the process: move it
            # out of the collector's reach, or each full collection scans it all and stalls the loop ~200 ms
            gc.collect()
            gc.freeze()
        self.service.notify()

    async def wait_ready(self, timeout: float) -> bool:
        """True once warmed up; False if loading failed or `timeout` s passed."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.service is not None and self.service.ready:
                return True
            if self.engine is not None and self.engine.state == EngineState.FAILED:
                return False
            await asyncio.sleep(0.02)
        return False

    def request_stop(self, force: bool = False) -> None:
        """Begin the graceful stop (idempotent); `force` cuts the drain short."""
        if self._stopping is None:
            self._stopping = asyncio.ensure_future(self.stop())
        elif force:
            log.warning("second stop signal: not waiting for the remaining requests")
            if self.http is not None:
                self.http.force_exit = True
            if self.grpc is not None:
                self._force_task = asyncio.ensure_future(self.grpc.server.stop(0))

    async def stop(self) -> None:
        """Readiness false, stop accepting, answer the accepted requests, end everything."""
        s = self.settings
        started = time.monotonic()
        assert self.service is not None and self.batcher is not None and self.engine is not None
        self.service.begin_drain()
        log.info("stopping: readiness is false, no new connections; answering %d accepted request(s)",
                 self.service.inflight)
        if self.http is not None:
            self.http.should_exit = True
        grpc_stop = asyncio.ensure_future(self.grpc.stop(s.drain_timeout_s)) if self.grpc is not None else None
        waits = [t for t in (self._http_task, grpc_stop) if t is not None]
        try:
            await asyncio.wait_for(asyncio.gather(*waits, return_exceptions=True), timeout=s.drain_timeout_s + 1)
        except TimeoutError:
            log.warning("the drain timeout passed with requests still open")
        def left() -> float:
            return max(0.0, s.drain_timeout_s - (time.monotonic() - started))

        try:
            await asyncio.wait_for(self.service.wait_idle(), timeout=left())
        except TimeoutError:
            log.warning("%d request(s) still unanswered after the %.0f s drain timeout", self.service.inflight,
                        s.drain_timeout_s)
        try:
            await asyncio.wait_for(self.batcher.close(), timeout=max(1.0, left()))
        except TimeoutError:
            log.warning("the batcher did not finish in time")
        await asyncio.get_running_loop().run_in_executor(None, self.engine.stop, 5.0)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        log.info("stopped after %.1f s", time.monotonic() - started)
        self.stopped.set()


async def serve(settings: ServiceSettings, load: Callable[[], Estimator] | None = None) -> int:
    """Start, serve until SIGTERM/SIGINT, drain, return the exit code (0)."""
    app = ServiceApp(settings, load)
    loop = asyncio.get_running_loop()
    await app.start()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, lambda: app.request_stop(force=app._stopping is not None))
    try:
        await app.stopped.wait()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
    return 0


def run(settings: ServiceSettings, load: Callable[[], Estimator] | None = None) -> int:
    """Blocking entry point (a fresh event loop)."""
    return asyncio.run(serve(settings, load))
