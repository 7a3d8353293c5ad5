"""The RoI-level batcher and the engine worker, driven with a stub estimator (no model needed)."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from service.batcher import Batcher
from service.engine import Engine, EngineState
from service.errors import ErrorKind, ServiceError
from service.metrics import ServiceMetrics
from service.pose_service import PoseService
from service.settings import ServiceSettings
from tests.service.stub_estimator import StubEstimator, StubRoI


def rois(n: int, tag: str, start: int = 0) -> list[StubRoI]:
    return [StubRoI(start + i, 1, 0, (float(10 * i), float(i), 5.0 + i, 5.0), tag) for i in range(n)]


class Rig:
    """An engine over a stub estimator and a batcher in front of it (inside a running loop)."""

    def __init__(self, stub: StubEstimator, max_batch_rois: int = 8, max_wait_ms: float = 20.0,
                 max_queue_rois: int = 64, watchdog_s: float = 10.0) -> None:
        self.stub = stub
        self.metrics = ServiceMetrics()
        self.engine = Engine(lambda: stub, watchdog_s=watchdog_s, warmup_batch_sizes=(1,))
        self.batcher = Batcher(self.engine, self.metrics, max_batch_rois=max_batch_rois, max_wait_ms=max_wait_ms,
                               max_queue_rois=max_queue_rois, retry_after_s=2)

    async def __aenter__(self) -> Rig:
        self.engine.start()
        await asyncio.get_running_loop().run_in_executor(None, self.engine.loaded.wait, 10)
        assert self.engine.state == EngineState.READY
        self.batcher.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self.stub.gate is not None:
            self.stub.gate.set()
        if self.engine.live:
            await asyncio.wait_for(self.batcher.close(), 10)
        self.engine.stop(2.0)

    def submit(self, items: list[StubRoI], deadline: float | None = None) -> list[asyncio.Future]:
        return self.batcher.submit(items, deadline, self.batcher.reserve(len(items)))

    def counter(self, name: str, **labels: str) -> float:
        return self.metrics.registry.get_sample_value(name, labels or None) or 0.0


async def gather_codes(futures: list[asyncio.Future]) -> list[str]:
    out = []
    for r in await asyncio.gather(*futures, return_exceptions=True):
        out.append(r.code if isinstance(r, ServiceError) else "ok")
    return out


def test_rois_of_concurrent_requests_share_one_batch_and_come_back_to_their_request():
    async def main() -> None:
        async with Rig(StubEstimator(), max_batch_rois=8, max_wait_ms=100) as rig:
            reqs = {"a": rois(2, "a"), "b": rois(3, "b"), "c": rois(1, "c")}
            futs = {k: rig.submit(v) for k, v in reqs.items()}
            for k, fs in futs.items():
                results = await asyncio.gather(*fs)
                for roi, res in zip(reqs[k], results, strict=True):
                    assert res.estimate.detection == roi.detection
                    assert res.estimate.t[0] == roi.bbox[0] and res.estimate.t[2] == 1000.0 + roi.bbox[2]
                    assert res.batch_size == 6
            assert rig.stub.batches == [6]
            assert [r.tag for r in rig.stub.seen] == ["a", "a", "b", "b", "b", "c"]  # oldest first
    asyncio.run(main())


def test_a_request_larger_than_a_batch_is_split_in_order():
    async def main() -> None:
        async with Rig(StubEstimator(), max_batch_rois=4, max_wait_ms=0) as rig:
            items = rois(10, "big")
            results = await asyncio.gather(*rig.submit(items))
            assert [r.estimate.detection for r in results] == list(range(10))
            assert rig.stub.batches == [4, 4, 2]
            assert rig.metrics.registry.get_sample_value("pvit6d_batch_size_rois_count") == 3
    asyncio.run(main())


def test_rois_of_several_views_count_their_crops_against_the_batch_and_the_queue():
    async def main() -> None:
        stub = StubEstimator()
        stub.gate = threading.Event()
        async with Rig(stub, max_batch_rois=8, max_wait_ms=0, max_queue_rois=20) as rig:
            first = rig.batcher.submit(rois(1, "first"), None, rig.batcher.reserve(1))
            while not stub.batches:  # on the device, gated: the rest queues up behind it
                await asyncio.sleep(0.005)
            nine = rois(2, "nine", start=1)  # 2 RoIs at 9 views: 18 crops, one more than a batch each
            futs = rig.batcher.submit(nine, None, rig.batcher.reserve(18), crops_per_roi=9)
            assert rig.batcher.load == 18 and rig.batcher.queued == 18
            with pytest.raises(ServiceError) as info:
                rig.batcher.reserve(3)  # 18 + 3 > 20 crops, although only 3 RoIs are queued
            assert info.value.code == "overloaded" and "18 of 20 crops" in info.value.message
            held = rig.batcher.reserve(2)
            with pytest.raises(ValueError, match="2 RoIs of 3 crops submitted under a reservation of 2 crops"):
                rig.batcher.submit(rois(2, "three", start=3), None, held, crops_per_roi=3)
            held.release()
            assert rig.batcher.load == 18
            futs += rig.batcher.submit(rois(1, "one", start=3), None, rig.batcher.reserve(1))
            stub.gate.set()
            results = await asyncio.gather(*first, *futs)
            assert [r.estimate.detection for r in results] == [0, 1, 2, 3]
            # a 9-crop RoI is over the bound of 8 and goes alone; the 1-crop RoI cannot join it
            assert stub.batches == [1, 1, 1, 1]
            crops = rig.metrics.registry.get_sample_value
            assert crops("pvit6d_batch_size_crops_sum") == 1 + 9 + 9 + 1
            assert rig.batcher.load == 0
        async with Rig(StubEstimator(), max_batch_rois=8, max_wait_ms=50) as rig:
            a = rig.batcher.submit(rois(2, "a"), None, rig.batcher.reserve(6), crops_per_roi=3)
            b = rig.batcher.submit(rois(3, "b", start=2), None, rig.batcher.reserve(3))
            await asyncio.gather(*a, *b)
            assert rig.stub.batches == [4, 1]  # 3 + 3 + 1 + 1 = 8 crops, then the last 1-crop RoI
    asyncio.run(main())


def test_full_queue_rejects_at_once_then_everything_admitted_succeeds():
    async def main() -> None:
        stub = StubEstimator()
        stub.gate = threading.Event()
        async with Rig(stub, max_batch_rois=2, max_wait_ms=0, max_queue_rois=4) as rig:
            running = rig.submit(rois(2, "run"))
            while not stub.batches:  # the first batch is on the device, gated
                await asyncio.sleep(0.005)
            queued = [rig.submit(rois(1, f"q{i}")) for i in range(4)]
            assert rig.batcher.load == 4
            rejections = []
            for _ in range(10):
                t0 = time.monotonic()
                with pytest.raises(ServiceError) as info:
                    rig.batcher.reserve(1)
                rejections.append(time.monotonic() - t0)
                assert info.value.kind == ErrorKind.OVERLOADED and info.value.code == "overloaded"
                assert info.value.retry_after_s == 2 and info.value.http_status == 503
            assert max(rejections) < 0.05
            stub.gate.set()
            codes = await gather_codes(running + [f for q in queued for f in q])
            assert codes == ["ok"] * 6
            assert rig.batcher.load == 0
    asyncio.run(main())


def test_expired_rois_are_dropped_before_the_device_and_counted():
    async def main() -> None:
        stub = StubEstimator()
        stub.gate = threading.Event()
        async with Rig(stub, max_batch_rois=8, max_wait_ms=0) as rig:
            first = rig.submit(rois(1, "first"))
            while not stub.batches:
                await asyncio.sleep(0.005)
            late = rig.submit(rois(3, "late"), deadline=time.monotonic() + 0.05)
            fresh = rig.submit(rois(2, "fresh"))
            await asyncio.sleep(0.1)
            stub.gate.set()
            assert await gather_codes(first) == ["ok"]
            assert await gather_codes(late) == ["deadline_exceeded"] * 3
            assert await gather_codes(fresh) == ["ok"] * 2
            assert [r.tag for r in stub.seen] == ["first", "fresh", "fresh"]
            assert rig.engine.rois_processed == 3
            assert rig.batcher.expired == 3 and rig.counter("pvit6d_rois_expired_total") == 3
            assert rig.batcher.load == 0
    asyncio.run(main())


def test_cancelled_rois_leave_the_queue_and_never_reach_the_device():
    async def main() -> None:
        stub = StubEstimator()
        stub.gate = threading.Event()
        async with Rig(stub, max_batch_rois=8, max_wait_ms=0, max_queue_rois=8) as rig:
            first = rig.submit(rois(1, "first"))
            while not stub.batches:
                await asyncio.sleep(0.005)
            gone = rig.submit(rois(4, "gone"))
            assert rig.batcher.load == 4
            for f in gone:
                f.cancel()
            await asyncio.sleep(0)  # done-callbacks run
            assert rig.batcher.load == 0
            stub.gate.set()
            await asyncio.gather(*first)
            await asyncio.sleep(0.05)
            assert [r.tag for r in stub.seen] == ["first"]
            assert rig.batcher.cancelled == 4 and rig.counter("pvit6d_rois_cancelled_total") == 4
    asyncio.run(main())


def test_a_caller_cancelled_at_its_deadline_has_its_rois_expired_and_one_cancelled_early_has_them_cancelled():
    """Regression (a CI failure): gRPC cancels a call when its deadline passes, racing the service's own
    timeout. RoIs of a caller cancelled at its deadline count as expired; before it, as cancelled."""
    async def main() -> None:
        stub = StubEstimator()
        stub.gate = threading.Event()
        async with Rig(stub, max_batch_rois=8, max_wait_ms=0, max_queue_rois=8) as rig:
            service = PoseService(ServiceSettings(), rig.engine, rig.batcher, rig.metrics, ThreadPoolExecutor(1))
            first = rig.submit(rois(1, "first"))
            while not stub.batches:
                await asyncio.sleep(0.005)
            for tag, deadline_in, block_s in (("at-deadline", 0.1, 0.15), ("early", 5.0, 0.0)):
                call = asyncio.ensure_future(service._run_rois(rois(2, tag), time.monotonic() + deadline_in,
                                                               rig.batcher.reserve(2), 1))
                while rig.batcher.queued < 2:
                    await asyncio.sleep(0.001)
                time.sleep(block_s)  # the loop is blocked past the deadline: the cancel wakes the call first
                call.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await call
                assert rig.batcher.load == 0
            assert rig.batcher.expired == 2 and rig.counter("pvit6d_rois_expired_total") == 2
            assert rig.batcher.cancelled == 2 and rig.counter("pvit6d_rois_cancelled_total") == 2
            stub.gate.set()
            assert await gather_codes(first) == ["ok"]
            await asyncio.sleep(0.05)
            assert [r.tag for r in stub.seen] == ["first"]
    asyncio.run(main())


def test_a_roi_cancelled_just_before_its_batch_is_taken_is_skipped():
    """Regression (found by the batcher state machine): a future cancelled in the same loop step in
    which the batch is taken is done before its done-callback marks it; taking it crashed the batching
    task (expired deadline) or sent it to the model anyway."""
    async def main() -> None:
        stub = StubEstimator()
        stub.gate = threading.Event()
        async with Rig(stub, max_batch_rois=8, max_wait_ms=0, max_queue_rois=16) as rig:
            first = rig.submit(rois(1, "first"))
            while not stub.batches:
                await asyncio.sleep(0.005)
            expired = rig.submit(rois(2, "expired"), deadline=time.monotonic() - 1)
            plain = rig.submit(rois(2, "plain"))
            for f in expired + plain:
                f.cancel()
            assert rig.batcher._take() == []  # same loop step: the done-callbacks have not run yet
            await asyncio.sleep(0)
            kept = rig.submit(rois(1, "kept"))
            stub.gate.set()
            await asyncio.gather(*first)
            assert (await asyncio.gather(*kept))[0].estimate.detection == 0
            await asyncio.sleep(0.05)
            assert [r.tag for r in stub.seen] == ["first", "kept"]
            assert rig.batcher.load == 0 and rig.batcher.cancelled == 4
    asyncio.run(main())


def test_an_exception_fails_only_its_batch_and_the_worker_goes_on():
    async def main() -> None:
        stub = StubEstimator()
        stub.fail_every = 2
        async with Rig(stub, max_batch_rois=2, max_wait_ms=0) as rig:
            codes = []
            for i in range(6):
                codes.append(await gather_codes(rig.submit(rois(2, f"r{i}"))))
            assert codes == [["ok", "ok"], ["inference_failed"] * 2] * 3
            assert rig.counter("pvit6d_batch_failures_total", reason="exception") == 3
            assert rig.engine.live and rig.engine.ready
    asyncio.run(main())


def test_a_wrong_number_of_results_fails_the_batch():
    async def main() -> None:
        stub = StubEstimator()
        real = stub.predict
        stub.predict = lambda rs: real(rs)[:-1]  # type: ignore[method-assign]
        async with Rig(stub, max_batch_rois=4, max_wait_ms=0) as rig:
            assert await gather_codes(rig.submit(rois(3, "x"))) == ["inference_failed"] * 3
            stub.predict = real  # type: ignore[method-assign]
            assert await gather_codes(rig.submit(rois(3, "y"))) == ["ok"] * 3
    asyncio.run(main())


def test_a_hung_batch_trips_the_watchdog_and_marks_the_engine_not_live():
    async def main() -> None:
        stub = StubEstimator()
        stub.hang_s = 1.5
        async with Rig(stub, max_batch_rois=1, max_wait_ms=0, watchdog_s=0.3) as rig:
            stuck = rig.submit(rois(1, "stuck"))
            while not stub.batches:
                await asyncio.sleep(0.005)
            queued = rig.submit(rois(2, "queued"))
            t0 = time.monotonic()
            assert await gather_codes(stuck) == ["inference_timeout"]
            assert time.monotonic() - t0 < 1.2
            assert await gather_codes(queued) == ["engine_hung"] * 2
            assert rig.engine.state == EngineState.HUNG and not rig.engine.live and not rig.engine.ready
            with pytest.raises(ServiceError) as info:
                rig.batcher.reserve(1)
            assert info.value.kind == ErrorKind.UNAVAILABLE and info.value.code == "engine_hung"
            assert rig.counter("pvit6d_batch_failures_total", reason="watchdog") == 1
            await asyncio.sleep(1.5)  # let the stuck stub return before the rig closes
    asyncio.run(main())


def test_the_oldest_roi_waits_at_most_max_wait_and_a_full_batch_goes_at_once():
    async def main() -> None:
        async with Rig(StubEstimator(), max_batch_rois=4, max_wait_ms=1000) as rig:
            t0 = time.monotonic()
            await asyncio.gather(*rig.submit(rois(1, "alone")))
            alone = time.monotonic() - t0
            t0 = time.monotonic()
            await asyncio.gather(*rig.submit(rois(4, "full")))
            full = time.monotonic() - t0
            assert 0.98 <= alone < 3.0
            assert full < 0.5
    asyncio.run(main())
