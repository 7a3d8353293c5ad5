"""One connection of service/http_protocol.py driven without sockets: bytes in with `send`, the server's
answers read from a fake transport, a small ASGI app whose answers can be held back by a gate."""

from __future__ import annotations

import asyncio
import re
from typing import Any

from uvicorn.config import Config
from uvicorn.server import ServerState

from service.http_protocol import HttpLimits, LimitedHttpProtocol, limited_protocol

STATUS = re.compile(rb"HTTP/1\.1 (\d{3}) ")


class FakeTransport(asyncio.Transport):
    """Records what is written; close() reports the connection lost on the next loop turn, as asyncio does."""

    def __init__(self, protocol: asyncio.Protocol) -> None:
        super().__init__()
        self.protocol = protocol
        self.written = bytearray()
        self.closed = False
        self.eof = False
        self.reading = True

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if not self.closed and not self.eof:
            self.written += data

    def write_eof(self) -> None:
        self.eof = True

    def can_write_eof(self) -> bool:
        return True

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            asyncio.get_running_loop().call_soon(self.protocol.connection_lost, None)

    def is_closing(self) -> bool:
        return self.closed

    def pause_reading(self) -> None:
        self.reading = False

    def resume_reading(self) -> None:
        self.reading = True

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return {"sockname": ("127.0.0.1", 8000), "peername": ("127.0.0.1", 40000)}.get(name, default)


class EchoApp:
    """Reads the whole body, answers 200 `ok <body length>`; while `gate` is clear, answers wait for it."""

    def __init__(self) -> None:
        self.gate = asyncio.Event()
        self.gate.set()
        self.calls = 0

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        self.calls += 1
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            size += len(message.get("body", b""))
            if not message.get("more_body", False):
                break
        await self.gate.wait()
        body = b"ok %d" % size
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"text/plain"), (b"content-length", b"%d" % len(body))]})
        await send({"type": "http.response.body", "body": body})


def protocol_class(**limits: Any) -> type[LimitedHttpProtocol]:
    return limited_protocol(HttpLimits(**limits))


class Connection:
    """A connection made at once (inside a running loop)."""

    def __init__(self, cls: type[LimitedHttpProtocol], app: EchoApp | None = None) -> None:
        self.app = app or EchoApp()
        config = Config(self.app, lifespan="off", log_config=None, ws="none", http=cls, proxy_headers=False)
        config.load()
        self.protocol = cls(config=config, server_state=ServerState(), app_state={})
        self.transport = FakeTransport(self.protocol)
        self.protocol.connection_made(self.transport)

    def send(self, data: bytes) -> None:
        self.protocol.data_received(data)

    async def settle(self, turns: int = 20) -> None:
        for _ in range(turns):
            await asyncio.sleep(0)

    def statuses(self) -> list[int]:
        return [int(m.group(1)) for m in STATUS.finditer(bytes(self.transport.written))]

    def text(self) -> str:
        return bytes(self.transport.written).decode("latin-1")


def run(coro: Any) -> Any:
    return asyncio.run(coro)
