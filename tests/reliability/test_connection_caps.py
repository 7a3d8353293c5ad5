"""Connection caps at their edge, against the server in its own process (stub engine): PVIT6D_MAX_CONNECTIONS
(REST), PVIT6D_GRPC_MAX_CONNECTIONS and PVIT6D_GRPC_MAX_CONCURRENT_STREAMS, each set low. Exactly that
many are admitted, the next is refused (REST: 503 + Retry-After at once; gRPC: the connection closed at
accept, UNAVAILABLE; a stream: it waits in the client), and once one closes a new one is admitted."""

from __future__ import annotations

import asyncio
import socket
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from pvit6d.client import GrpcPoseClient
from pvit6d.grpc_stubs import load_contract
from tests.reliability.hostile_clients import exchange
from tests.reliability.service_process import ServiceProcess
from tests.service import images

pytestmark = pytest.mark.reliability

REST_CAP, GRPC_CAP, STREAMS = 50, 20, 8
READY = b"GET /healthz/ready HTTP/1.1\r\nHost: t\r\n\r\n"
OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]  # a channel of its own connection, not a shared one


@pytest.fixture(scope="module")
def capped_server(tmp_path_factory):
    env = {"PVIT6D_WARMUP_BATCH_SIZES": "1", "STUB_SERVICE_TIME_S": "0.002", "PVIT6D_MAX_CONNECTIONS": REST_CAP,
           "PVIT6D_GRPC_MAX_CONNECTIONS": GRPC_CAP, "PVIT6D_GRPC_MAX_CONCURRENT_STREAMS": STREAMS,
           "PVIT6D_HEADER_TIMEOUT_S": 120}  # admitted connections stay open, idle, for the whole check
    proc = ServiceProcess(tmp_path_factory.mktemp("caps") / "server.log", env,
                          module="tests.reliability.stub_service").start()
    time.sleep(0.5)  # the readiness probe's connections are closed
    yield proc
    proc.stop()


def request_on(sock: socket.socket, data: bytes) -> str:
    """One request on an open connection; its answer's status (the connection stays open)."""
    sock.sendall(data)
    received = b""
    while b"\r\n\r\n" not in received:
        chunk = sock.recv(65536)
        if not chunk:
            return "closed"
        received += chunk
    head, _, body = received.partition(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    length = next(int(line.split(b":")[1]) for line in lines if line.lower().startswith(b"content-length"))
    while len(body) < length:
        body += sock.recv(65536)
    return head[9:12].decode()


def until(fn, timeout_s: float = 5.0) -> str:
    """fn() until it returns "ok" or the time passes; its last answer."""
    deadline = time.monotonic() + timeout_s
    while (answer := fn()) != "ok" and time.monotonic() < deadline:
        time.sleep(0.1)
    return answer


def rest_cap(port: int) -> dict[str, object]:
    admitted = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(REST_CAP)]
    try:
        served = [request_on(s, READY) for s in admitted]
        over = [exchange(port, READY) for _ in range(5)]
        admitted.pop(0).close()
        again = until(lambda: "ok" if exchange(port, READY)[0] == "200" else "refused")
        return {"served": served.count("200"), "over": [status for status, _ in over],
                "retry_after": all(b"retry-after: 1" in answer for _, answer in over), "again": again}
    finally:
        for s in admitted:
            s.close()


def health(channel: grpc.Channel) -> str:
    try:
        health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
        return "ok"
    except grpc.RpcError as exc:
        return exc.code().name


def grpc_cap(target: str) -> dict[str, object]:
    channels = [grpc.insecure_channel(target, options=OWN_CONNECTION) for _ in range(GRPC_CAP)]
    try:
        served = [health(c) for c in channels]
        with grpc.insecure_channel(target, options=OWN_CONNECTION) as extra:
            over = health(extra)
        channels.pop(0).close()

        def fresh() -> str:
            with grpc.insecure_channel(target, options=OWN_CONNECTION) as c:
                return health(c)

        return {"served": served.count("ok"), "over": over, "again": until(fresh)}
    finally:
        for c in channels:
            c.close()


async def stream_cap(target: str) -> dict[str, object]:
    contract = load_contract()
    with GrpcPoseClient("127.0.0.1:1") as builder:  # builds the message only
        frame = builder.request(images.png(images.scene(2)), images.CAMERA,
                                [{"obj_id": 1, "bbox": [40.0, 50.0, 60.0, 40.0]}]).SerializeToString()

    def open_stream(channel: grpc.aio.Channel):
        return channel.stream_stream(contract.method_path("StreamPoses"), request_serializer=None,
                                     response_deserializer=contract.StreamPosesResponse.FromString)()

    async with grpc.aio.insecure_channel(target, options=OWN_CONNECTION) as one, \
            grpc.aio.insecure_channel(target, options=OWN_CONNECTION) as other:
        streams = [open_stream(one) for _ in range(STREAMS)]
        for s in streams:
            await s.write(frame)
        answered = 0
        for s in streams:
            answered += (await asyncio.wait_for(s.read(), 10)).HasField("result")
        waiting = open_stream(one)
        write = asyncio.ensure_future(waiting.write(frame))  # its first write waits for a stream of the connection
        done, _ = await asyncio.wait({write}, timeout=3.0)
        waited = not done
        elsewhere = open_stream(other)
        await asyncio.wait_for(elsewhere.write(frame), 10)
        elsewhere_answered = (await asyncio.wait_for(elsewhere.read(), 10)).HasField("result")
        await asyncio.wait_for(streams[0].done_writing(), 10)
        assert await asyncio.wait_for(streams[0].code(), 10) == grpc.StatusCode.OK
        await asyncio.wait_for(write, 10)
        then = (await asyncio.wait_for(waiting.read(), 10)).HasField("result")
        for s in [*streams[1:], waiting, elsewhere]:
            await asyncio.wait_for(s.done_writing(), 10)
            await asyncio.wait_for(s.code(), 10)
    return {"answered": answered, "waited": waited, "then": then, "elsewhere": elsewhere_answered}


def test_connection_caps_hold_exactly_at_their_setting(capped_server, figures):
    rest = rest_cap(capped_server.http_port)
    rpc = grpc_cap(capped_server.grpc_target)
    streams = asyncio.run(stream_cap(capped_server.grpc_target))
    ok = (rest["served"] == REST_CAP and rest["over"] == ["503"] * 5 and rest["retry_after"] and rest["again"] == "ok"
          and rpc["served"] == GRPC_CAP and rpc["over"] == "UNAVAILABLE" and rpc["again"] == "ok"
          and streams == {"answered": STREAMS, "waited": True, "then": True, "elsewhere": True})
    figures.record("connection_caps", passed=ok,
                   measured=f"REST cap {REST_CAP}: {rest['served']} connections served and held, the next 5 answered "
                            f"{'/'.join(sorted(set(rest['over'])))}"
                            f"{' + Retry-After' if rest['retry_after'] else ''} at once, a new one served after one "
                            f"closed ({rest['again']}); gRPC cap {GRPC_CAP}: {rpc['served']} connections served, the "
                            f"next {rpc['over']} (closed at accept), a new one served after one closed "
                            f"({rpc['again']}); streams cap {STREAMS}: {streams['answered']} streams on one connection "
                            f"answered, the next {'waited (unsent for 3 s)' if streams['waited'] else 'went at once'}"
                            f" and was {'answered' if streams['then'] else 'not answered'} once one ended; one more "
                            f"on another connection {'answered at once' if streams['elsewhere'] else 'not answered'}",
                   rest=rest, grpc=rpc, streams=streams)
    assert rest["served"] == REST_CAP and rest["over"] == ["503"] * 5 and rest["retry_after"], rest
    assert rest["again"] == "ok", rest
    assert rpc == {"served": GRPC_CAP, "over": "UNAVAILABLE", "again": "ok"}, rpc
    assert streams == {"answered": STREAMS, "waited": True, "then": True, "elsewhere": True}, streams
