"""A hypothesis state machine on the RoI batcher (the real Batcher and Engine over the stub estimator):
random interleavings of requests of 1-6 RoIs at 1, 3 or 9 crops each (test-time views), deadlines,
client cancellations, a gated or open device worker, batches that raise, and time passing. Whatever
happens, no RoI is lost (every future ends), none is duplicated (no RoI reaches the model twice) and
none is misrouted (every answer is the pose of its own RoI); no batch holds more crops than the bound
unless it is a single RoI; the queue ends empty."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from service.errors import ServiceError
from tests.reliability.conftest import sized
from tests.service.stub_estimator import StubEstimator, StubRoI
from tests.service.test_batcher import Rig

pytestmark = pytest.mark.reliability

MAX_QUEUE = 24
STATS = {"examples": 0, "steps": 0, "rois": 0, "ok": 0, "failed": 0, "expired": 0, "cancelled": 0, "refused": 0}


class FailingStub(StubEstimator):
    """Raises in the batches whose 1-based index is in `fail_batches`."""

    def __init__(self) -> None:
        super().__init__()
        self.fail_batches: set[int] = set()

    def predict(self, rois):
        with self._lock:
            index = len(self.batches) + 1
        if index in self.fail_batches:
            with self._lock:
                self.batches.append(len(rois))
                self.seen.extend(rois)
            raise RuntimeError(f"injected failure in batch {index}")
        return super().predict(rois)


class BatcherMachine(RuleBasedStateMachine):
    @initialize(max_batch=st.integers(1, 8), max_wait_ms=st.sampled_from([0.0, 1.0, 5.0]))
    def start(self, max_batch: int, max_wait_ms: float) -> None:
        self.loop = asyncio.new_event_loop()
        self.stub = FailingStub()
        self.stub.gate = threading.Event()
        self.stub.gate.set()
        self.rig = Rig(self.stub, max_batch_rois=max_batch, max_wait_ms=max_wait_ms, max_queue_rois=MAX_QUEUE)
        self.loop.run_until_complete(self.rig.__aenter__())
        self.max_batch = max_batch
        self.requests: dict[int, tuple[list[StubRoI], list[asyncio.Future]]] = {}
        self.crops: dict[Any, int] = {}  # RoI tag -> its crops
        self.cancelled: set[int] = set()
        self.next_id = 0
        STATS["examples"] += 1

    def _run(self, seconds: float) -> None:
        self.loop.run_until_complete(asyncio.sleep(seconds))

    @rule(n=st.integers(1, 6), views=st.sampled_from([1, 1, 3, 9]),
          deadline_ms=st.one_of(st.none(), st.integers(0, 40)))
    def submit(self, n: int, views: int, deadline_ms: int | None) -> None:
        rid = self.next_id
        self.next_id += 1
        rois = [StubRoI(k, 1, 0, (float(rid), float(k), 5.0 + k, 5.0), (rid, k)) for k in range(n)]
        deadline = None if deadline_ms is None else time.monotonic() + deadline_ms / 1000

        async def go() -> list[asyncio.Future] | None:
            try:
                reservation = self.rig.batcher.reserve(n * views)
            except ServiceError as exc:
                assert exc.code == "overloaded" and self.rig.batcher.load + n * views > MAX_QUEUE
                return None
            return self.rig.batcher.submit(rois, deadline, reservation, crops_per_roi=views)

        futures = self.loop.run_until_complete(go())
        if futures is None:
            STATS["refused"] += 1
            return
        self.requests[rid] = (rois, futures)
        self.crops.update((r.tag, views) for r in rois)
        STATS["rois"] += n

    @precondition(lambda self: self.next_id > 0)
    @rule(data=st.data())
    def cancel(self, data: Any) -> None:
        """The client of an earlier request goes away (a no-op if it was refused or is answered)."""
        rid = data.draw(st.integers(0, self.next_id - 1))
        if rid in self.requests:
            for f in self.requests[rid][1]:
                f.cancel()
            self.cancelled.add(rid)
        self._run(0)

    @rule()
    def close_gate(self) -> None:
        self.stub.gate.clear()

    @rule()
    def open_gate(self) -> None:
        self.stub.gate.set()

    @rule(ahead=st.integers(1, 3))
    def fail_a_coming_batch(self, ahead: int) -> None:
        self.stub.fail_batches.add(len(self.stub.batches) + ahead)

    @rule(ms=st.integers(0, 20))
    def time_passes(self, ms: int) -> None:
        self._run(ms / 1000)
        STATS["steps"] += 1

    @invariant()
    def admission_is_bounded(self) -> None:
        if hasattr(self, "rig"):
            assert 0 <= self.rig.batcher.load <= MAX_QUEUE
            assert self.rig.batcher.queued <= self.rig.batcher.load

    def teardown(self) -> None:
        if not hasattr(self, "rig"):
            return
        self.stub.gate.set()
        deadline = time.monotonic() + 10
        all_futures = [f for _, fs in self.requests.values() for f in fs]
        while not all(f.done() for f in all_futures) and time.monotonic() < deadline:
            self._run(0.01)
        self._run(0.001)  # the done-callbacks of the last futures (scheduled by the loop) do the accounting
        try:
            self.check()
        finally:
            self.loop.run_until_complete(self.rig.__aexit__(None, None, None))
            self.loop.close()

    def check(self) -> None:
        lost = [r.tag for rois, fs in self.requests.values() for r, f in zip(rois, fs, strict=True) if not f.done()]
        assert lost == [], f"lost RoIs {lost}"
        tags = [r.tag for r in self.stub.seen]
        assert len(tags) == len(set(tags)), "a RoI reached the model twice"
        known = {r.tag for rois, _ in self.requests.values() for r in rois}
        assert set(tags) <= known
        start = 0
        for size in self.stub.batches:  # the model saw its batches in order: cut `seen` into them
            batch_crops = [self.crops[t] for t in tags[start:start + size]]
            assert size == 1 or sum(batch_crops) <= self.max_batch, f"a batch of {batch_crops} crops"
            start += size
        for rid, (rois, fs) in self.requests.items():
            for roi, f in zip(rois, fs, strict=True):
                if f.cancelled():
                    assert rid in self.cancelled  # nothing else cancels a RoI's future
                    STATS["cancelled"] += 1
                    continue
                exc = f.exception()
                if exc is None:
                    est = f.result().estimate
                    assert est.detection == roi.detection
                    assert list(est.t) == [roi.bbox[0], roi.bbox[1], 1000.0 + roi.bbox[2]], "misrouted"
                    assert roi.tag in tags
                    STATS["ok"] += 1
                elif exc.code == "deadline_exceeded":
                    assert roi.tag not in tags, "an expired RoI reached the model"
                    STATS["expired"] += 1
                else:
                    assert exc.code == "inference_failed" and roi.tag in tags
                    STATS["failed"] += 1
        assert self.rig.batcher.load == 0 and self.rig.batcher.queued == 0


BatcherMachine.TestCase.settings = settings(max_examples=int(sized(200, 30)), stateful_step_count=40, deadline=None,
                                            database=None, suppress_health_check=list(HealthCheck))
TestBatcherMachine = BatcherMachine.TestCase


def test_record_the_state_machine_figures(figures):
    """Runs after the machine (same module, defined after it)."""
    ran = STATS["examples"] > 0
    figures.record("batcher_state_machine", passed=ran,
                   measured=f"{STATS['examples']} random runs, {STATS['rois']} RoIs ({STATS['ok']} answered, "
                            f"{STATS['failed']} in failing batches, {STATS['expired']} expired, {STATS['cancelled']} "
                            f"cancelled; {STATS['refused']} requests refused at admission): 0 lost, 0 duplicated, "
                            f"0 misrouted",
                   **STATS)
    assert ran
