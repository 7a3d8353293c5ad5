"""gRPC against hostile clients, from outside: the server in its own process (stub engine, default limits).

- Idle streams: hundreds of StreamPoses streams opened over a few connections and held without a frame
  (30 s; 10 s quick). Good calls (gRPC and REST, on their own connections) keep working with p99 under
  1 s; the server's RSS grows by less than 64 MiB; every held stream still answers a frame at the end;
  once closed, the server's sockets are back to their baseline.
- A slow consumer: one stream whose client sends frames as fast as it may, reads nothing for 4 s, then
  an answer every 50 ms. The server works ahead of the reader by no more than its frames in flight and
  the answers the client's HTTP/2 window holds, and stops there (counted: engine RoIs against answers
  read); its memory stays flat; other clients are served.
"""

from __future__ import annotations

import asyncio
import time

import grpc
import pytest

from pvit6d.client import GrpcPoseClient
from pvit6d.grpc_stubs import load_contract
from tests.reliability.conftest import sized
from tests.reliability.hostile_clients import GoodClient, GoodGrpc, open_sockets, percentile, wait_for_sockets
from tests.reliability.service_process import MIB, ServiceProcess
from tests.service import images

pytestmark = pytest.mark.reliability

IDLE_STREAMS, CONNECTIONS = 300, 4
HOLD_S = sized(30.0, 10.0)
SLOW_READ_EVERY_S, SLOW_S = 0.05, sized(15.0, 8.0)
IMAGE = images.png(images.scene(4))
ONE = [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}]
OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]


@pytest.fixture(scope="module")
def grpc_server(tmp_path_factory):
    env = {"PVIT6D_WARMUP_BATCH_SIZES": "1", "STUB_SERVICE_TIME_S": "0.002", "PVIT6D_MAX_QUEUE_ROIS": 1024}
    proc = ServiceProcess(tmp_path_factory.mktemp("grpc-edge") / "server.log", env,
                          module="tests.reliability.stub_service").start()
    yield proc
    proc.stop()


def frame() -> bytes:
    with GrpcPoseClient("127.0.0.1:1") as builder:  # builds the message only
        return builder.request(IMAGE, images.CAMERA, ONE).SerializeToString()


def stream_call(channel: grpc.aio.Channel):
    contract = load_contract()
    return channel.stream_stream(contract.method_path("StreamPoses"), request_serializer=None,
                                 response_deserializer=contract.StreamPosesResponse.FromString)()


def test_idle_streams_are_held_within_bounded_memory_while_good_calls_are_served(grpc_server, figures):
    pid = grpc_server.pid
    baseline = wait_for_sockets(pid, 0, 1.0)
    rss0 = grpc_server.rss()
    grpc_server.reset_peak()
    msg = frame()

    good_rpc, good_rest = GoodGrpc(grpc_server.grpc_target), GoodClient(grpc_server.http_url, every_s=0.2)

    async def hold() -> tuple[int, int, int, int]:
        channels = [grpc.aio.insecure_channel(grpc_server.grpc_target, options=OWN_CONNECTION)
                    for _ in range(CONNECTIONS)]
        streams = [stream_call(channels[i % CONNECTIONS]) for i in range(IDLE_STREAMS)]
        await asyncio.sleep(HOLD_S)
        held_sockets, peak = open_sockets(pid), grpc_server.peak_rss() - rss0
        await asyncio.to_thread(good_rpc.__exit__)
        await asyncio.to_thread(good_rest.__exit__)
        answered = 0
        for s in streams:  # every held stream still works: one frame each, then its end
            await asyncio.wait_for(s.write(msg), 30)
            answered += (await asyncio.wait_for(s.read(), 30)).HasField("result")
            await s.done_writing()
        codes = [await asyncio.wait_for(s.code(), 30) for s in streams]
        for c in channels:
            await c.close()
        return answered, sum(code == grpc.StatusCode.OK for code in codes), held_sockets, peak

    with good_rpc, good_rest:
        answered, ended_ok, held_sockets, peak = asyncio.run(hold())
    after = wait_for_sockets(pid, baseline, 5.0)
    good = good_rpc.latencies + good_rest.latencies
    failures = good_rpc.failures + good_rest.failures
    p99 = percentile(good, 99)
    ok = (answered == ended_ok == IDLE_STREAMS and not failures and p99 < 1.0 and peak < 64 * MIB
          and after <= baseline)
    figures.record("idle_grpc_streams", passed=ok,
                   measured=f"{IDLE_STREAMS} streams over {CONNECTIONS} connections held {HOLD_S:.0f} s without a "
                            f"frame: good calls meanwhile {len(good) - len(failures)} of {len(good)} ok (gRPC "
                            f"EstimatePoses + REST), p99 {p99 * 1000:.0f} ms; server peak RSS growth while held "
                            f"{peak / MIB:.1f} MiB; then each held stream answered a frame ({answered} of "
                            f"{IDLE_STREAMS}) and ended OK ({ended_ok}); server sockets {baseline} before, "
                            f"{held_sockets} while held, {after} after",
                   peak_growth_mib=peak / MIB, good_p99_s=p99, sockets_after=after)
    assert answered == ended_ok == IDLE_STREAMS
    assert failures == []
    assert p99 < 1.0, f"good calls p99 {p99:.3f} s"
    assert peak < 64 * MIB, f"peak RSS grew by {peak / MIB:.1f} MiB"
    assert after <= baseline


async def slow_consumer(server: ServiceProcess, options: list[tuple[str, int]], pause_s: float,
                        read_s: float, others: GoodGrpc) -> dict[str, object]:
    """One stream whose client sends frames as fast as it may, reads nothing for `pause_s`, then an answer every
    SLOW_READ_EVERY_S for `read_s`: how far the server got ahead of the reader (engine RoIs - answers read -
    the RoIs of `others`' calls meanwhile, one each)."""
    msg, engine0, others0 = frame(), server.gauge("pvit6d_engine_rois_total"), len(others.latencies)

    def lead(read: int) -> int:
        return int(server.gauge("pvit6d_engine_rois_total") - engine0) - read - (len(others.latencies) - others0)

    async with grpc.aio.insecure_channel(server.grpc_target, options=OWN_CONNECTION + options) as channel:
        call = stream_call(channel)
        sent = 0

        async def send() -> None:
            nonlocal sent
            while True:
                await call.write(msg)
                sent += 1

        sender = asyncio.ensure_future(send())
        await asyncio.sleep(pause_s / 2)
        paused = [lead(0)]
        await asyncio.sleep(pause_s / 2)
        paused.append(lead(0))
        read, reading, size = 0, [], 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < read_s:
            size = (await asyncio.wait_for(call.read(), 30)).ByteSize()
            read += 1
            if read % 10 == 0:
                reading.append(lead(read))
            await asyncio.sleep(SLOW_READ_EVERY_S)
        call.cancel()
        sender.cancel()
        await asyncio.gather(sender, return_exceptions=True)
    return {"paused": paused, "reading_max": max(reading), "read": read, "sent": sent, "answer_bytes": size}


def test_a_slow_stream_consumer_holds_the_server_to_its_windows(grpc_server, figures):
    """With the client's stream window fixed at HTTP/2's 64 KiB (no BDP probing) the server gets ahead of the
    reader by its frames in flight plus a window of answers, and stops there (it grows by at most the
    frames in flight from 2 s to 4 s unread, against hundreds of frames a second sent before); with gRPC's
    default window growth the client's own buffers hold more answers. Either way the server's memory stays
    flat (PVIT6D_GRPC_BDP_PROBE off: the frames it has not read are held to its own 64 KiB windows)."""
    frames_in_flight = 8  # PVIT6D_GRPC_MAX_STREAM_FRAMES_IN_FLIGHT, default
    rss0 = grpc_server.rss()
    grpc_server.reset_peak()
    with GoodGrpc(grpc_server.grpc_target) as good:
        fixed = asyncio.run(slow_consumer(grpc_server, [("grpc.http2.bdp_probe", 0)], 4.0, SLOW_S, good))
        grown = asyncio.run(slow_consumer(grpc_server, [], 4.0, SLOW_S / 2, good))
    peak = grpc_server.peak_rss() - rss0
    window_answers = 65535 // (int(fixed["answer_bytes"]) + 5)  # 5: gRPC's length prefix of each message
    bound = frames_in_flight + window_answers + 8  # in flight, the answers of the stream's window, a few in transit
    p99 = percentile(good.latencies, 99)
    stopped = fixed["paused"][1] - fixed["paused"][0] <= frames_in_flight  # (+-1: a good call under way)
    ok = (stopped and max(fixed["paused"]) <= bound and fixed["reading_max"] <= bound and peak < 32 * MIB
          and not good.failures and p99 < 1.0)
    figures.record("slow_stream_consumer", passed=ok,
                   measured=f"a stream whose client sends as fast as it may, reads nothing for 4 s, then an answer "
                            f"every {SLOW_READ_EVERY_S * 1000:.0f} ms: with a 64 KiB client window the server got "
                            f"{fixed['paused'][1]} frames ahead and stopped there ({fixed['paused'][0]} at 2 s, "
                            f"{fixed['paused'][1]} at 4 s; bound {bound}: {frames_in_flight} in flight + the "
                            f"{window_answers} answers of {fixed['answer_bytes']} B in a 64 KiB window + 8), at most "
                            f"{fixed['reading_max']} ahead while read slowly ({fixed['read']} answers); with gRPC's "
                            f"default window growth {grown['paused'][1]} ahead after 4 s (answers in the client's "
                            f"buffers); server peak RSS growth {peak / MIB:.1f} MiB; other calls meanwhile "
                            f"{len(good.latencies) - len(good.failures)} of {len(good.latencies)} ok, p99 "
                            f"{p99 * 1000:.0f} ms",
                   fixed=fixed, grown=grown, bound=bound, peak_growth_mib=peak / MIB, good_p99_s=p99)
    assert stopped and max(fixed["paused"]) <= bound, fixed
    assert fixed["reading_max"] <= bound, fixed
    assert peak < 32 * MIB, f"peak RSS grew by {peak / MIB:.1f} MiB"
    assert good.failures == [] and p99 < 1.0
