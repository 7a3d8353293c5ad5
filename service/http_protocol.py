"""The REST server's HTTP/1.1 protocol: uvicorn's httptools protocol with the limits a hostile client
meets at the edge, passed to uvicorn as `uvicorn.Config(http=limited_protocol(limits))`.

- Head deadline: a request's line and headers must arrive within `header_timeout_s` of the
  connection's start, or of the end of the previous answer on a kept-alive connection; the bytes
  that arrive do not reset it. Past it: 408 and close when part of a request came, a silent close
  when nothing did (an idle kept-alive connection). It never runs while a request is answered.
- Body deadline: a body may take `body_timeout_s` plus one second for every `body_min_rate_bytes_s`
  bytes that came, counted from the end of its head; time the server itself did not read (flow
  control) is not counted. Past it: 408 and close, or, when its answer is already being written,
  that answer is finished and the connection then closed.
- Head size (service/http_head.py): request line 414, a header line, the head in all and the number
  of headers 431; HTTP/1.1 without exactly one Host 400; anything the parser refuses (Content-Length
  with Transfer-Encoding, bad chunk sizes, NUL bytes) 400.
- A refused request is answered after the answers to the requests before it on the same connection
  (pipelining), then the connection is closed after a short linger: the client may still be sending
  what was refused, and closing on unread bytes would reset the connection before it reads the answer.
- Open connections: beyond `max_connections`, a new one is answered 503 with Retry-After at once
  and closed (with the same linger); it does not count toward the limit.

Every refusal has the REST error body `{"error": {"code", "message"}}` and `connection: close`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from asyncio import TimerHandle
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import httptools
from uvicorn.config import Config
from uvicorn.protocols.http.flow_control import FlowControl
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol, RequestResponseCycle
from uvicorn.server import ServerState

from service.http_head import HeadRefused, HeadScanner

if TYPE_CHECKING:
    from service.settings import ServiceSettings

log = logging.getLogger("pvit6d.service.http")

CHUNKED_PIECE_BYTES = 16 * 1024
"""A chunked body is parsed in pieces of at most this size: a request pipelined behind it is then found
within one piece, and its head is counted from the piece after (so at most this much over its limit)."""
LINGER_S = 2.0
LINGER_BYTES = 4 * 1024 * 1024
"""After a refusal, the connection's write side is closed and what the client still sends is read and
dropped for at most LINGER_S seconds and LINGER_BYTES bytes, then the connection is closed."""


@dataclass(frozen=True)
class HttpLimits:
    """The limits of service/settings.py that the protocol enforces."""

    header_timeout_s: float = 10.0
    body_timeout_s: float = 10.0
    body_min_rate_bytes_s: int = 16384
    max_request_line_bytes: int = 8192
    max_header_line_bytes: int = 8192
    max_header_bytes: int = 65536
    max_headers: int = 100
    max_connections: int = 4096
    retry_after_s: int = 1

    @classmethod
    def from_settings(cls, s: ServiceSettings) -> HttpLimits:
        return cls(header_timeout_s=s.header_timeout_s, body_timeout_s=s.body_timeout_s,
                   body_min_rate_bytes_s=s.body_min_rate_bytes_s, max_request_line_bytes=s.max_request_line_bytes,
                   max_header_line_bytes=s.max_header_line_bytes, max_header_bytes=s.max_header_bytes,
                   max_headers=s.max_headers, max_connections=s.max_connections, retry_after_s=s.retry_after_s)


def error_response(status: int, code: str, message: str, retry_after_s: int | None = None,
                   default_headers: list[tuple[bytes, bytes]] | None = None) -> bytes:
    """A complete HTTP/1.1 answer with the REST error body, closing the connection."""
    body = json.dumps({"error": {"code": code, "message": message}}).encode()
    head = [STATUS_LINE[status]]
    for name, value in default_headers or ():
        head += [name, b": ", value, b"\r\n"]
    head += [b"content-type: application/json\r\n", b"content-length: %d\r\n" % len(body), b"connection: close\r\n"]
    if retry_after_s is not None:
        head.append(b"retry-after: %d\r\n" % retry_after_s)
    return b"".join(head) + b"\r\n" + body


class TimedFlowControl(FlowControl):
    """uvicorn's flow control, also counting the seconds reading was paused (the server not reading)."""

    def __init__(self, transport: asyncio.Transport) -> None:
        super().__init__(transport)
        self._paused_s = 0.0
        self._paused_at: float | None = None

    def pause_reading(self) -> None:
        if not self.read_paused:
            self._paused_at = time.monotonic()
        super().pause_reading()

    def resume_reading(self) -> None:
        if self.read_paused and self._paused_at is not None:
            self._paused_s += time.monotonic() - self._paused_at
            self._paused_at = None
        super().resume_reading()

    def paused_s(self) -> float:
        """Seconds reading has been paused in all, the pause under way included."""
        now = time.monotonic()
        return self._paused_s + (now - self._paused_at if self._paused_at is not None else 0.0)


class LimitedHttpProtocol(HttpToolsProtocol):
    """One connection. `limits` and `admitted` (the connections counted against max_connections) are
    set per server by `limited_protocol`."""

    limits: ClassVar[HttpLimits] = HttpLimits()
    admitted: ClassVar[set[LimitedHttpProtocol]] = set()

    def __init__(self, config: Config, server_state: ServerState, app_state: dict[str, Any],
                 _loop: asyncio.AbstractEventLoop | None = None) -> None:
        super().__init__(config, server_state, app_state, _loop)
        lim = self.limits
        self._head = HeadScanner(lim.max_request_line_bytes, lim.max_header_line_bytes, lim.max_header_bytes,
                                 lim.max_headers)
        self._awaiting_head = True  # between requests or inside a head; False from its end to the message's end
        self._head_exact = True  # the head began at a known byte (False: inside a chunked-body piece)
        self._inexact_bytes = 0  # bytes of a head that began inside a piece, counted from the next piece
        self._began = False  # a message began and has not completed
        self._began_in_piece = False  # ... within the piece being parsed
        self._completed_in_piece = False  # a message completed within the piece being parsed
        self._url_bytes = 0
        self._header_count = 0
        self._hosts = 0
        self._body_left: int | None = None  # Content-Length bytes still to come; None: chunked
        self._body_pending = False  # the current request's body has not come whole
        self._body_since = 0.0
        self._body_bytes = 0
        self._body_paused0 = 0.0
        self._unanswered: deque[RequestResponseCycle] = deque()
        self._head_timer: TimerHandle | None = None
        self._body_timer: TimerHandle | None = None
        self._linger_timer: TimerHandle | None = None
        self._closing = False  # refused, timed out or over the limit: what comes is dropped
        self._pending: bytes | None = None  # a refusal waiting for the answers to the requests before it
        self._dropped = 0

    # -- connection -------------------------------------------------------------------------

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.flow = TimedFlowControl(transport)
        if len(self.admitted) >= self.limits.max_connections:
            self._closing = True
            log.debug("connection refused: %d open, the limit", len(self.admitted))
            self._answer_and_linger(error_response(
                503, "too_many_connections", f"the server has its limit of {self.limits.max_connections} open "
                "connections; retry later", self.limits.retry_after_s, self.server_state.default_headers))
            return
        self.admitted.add(self)
        self._arm_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self.admitted.discard(self)
        for timer in (self._head_timer, self._body_timer, self._linger_timer):
            if timer is not None:
                timer.cancel()
        self._head_timer = self._body_timer = self._linger_timer = None
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        self._unset_keepalive_if_required()
        if self._closing:
            self._drop(len(data))
            return
        view = memoryview(data)
        while view and not self._closing:
            try:
                n = self._piece_length(view)
            except HeadRefused as exc:
                self._refuse(exc)
                return
            piece, view = view[:n], view[n:]
            self._began_in_piece = self._completed_in_piece = False
            try:
                self.parser.feed_data(piece)
            except httptools.HttpParserUpgrade:
                if self._should_upgrade():  # only with uvicorn's ws protocols configured (the service has none)
                    self.admitted.discard(self)
                    self.handle_websocket_upgrade()
                    return
                log.debug("an Upgrade request, answered as plain HTTP/1.1")
            except httptools.HttpParserError as exc:
                cause = exc.__context__
                self._refuse(cause if isinstance(cause, HeadRefused) else
                             HeadRefused(400, "invalid_http", f"malformed HTTP request: {exc}"))
                return
            if self._awaiting_head and not self._head_exact and not self._began_in_piece:
                self._inexact_bytes += n
                if self._inexact_bytes > self.limits.max_header_bytes:
                    self._refuse(HeadRefused(431, "header_too_large", "the request line and headers are over "
                                             f"{self.limits.max_header_bytes} bytes"))
                    return

    def _piece_length(self, view: memoryview) -> int:
        """How many bytes to give the parser next: the head (scanned first), or the body in pieces that end
        where a head may begin."""
        if self._awaiting_head:
            if self._head_exact:
                return self._head.scan(bytes(view[:self._head.room + 1]))
            return min(len(view), self.limits.max_header_bytes + 1 - self._inexact_bytes)
        if self._body_left:
            return min(len(view), self._body_left)
        return min(len(view), CHUNKED_PIECE_BYTES)

    # -- parser callbacks -------------------------------------------------------------------

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._began = self._began_in_piece = True
        if self._completed_in_piece:  # pipelined behind a chunked body, inside one piece: not scanned
            self._head_exact = False
            self._inexact_bytes = 0
        self._url_bytes = self._header_count = self._hosts = 0

    def on_url(self, url: bytes) -> None:
        self._url_bytes += len(url)
        if self._url_bytes > self.limits.max_request_line_bytes:
            raise HeadRefused(414, "request_line_too_long",
                              f"the request line is over {self.limits.max_request_line_bytes} bytes")
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._header_count += 1
        if len(name) + len(value) + 2 > self.limits.max_header_line_bytes:
            raise HeadRefused(431, "header_too_large",
                              f"a header line is over {self.limits.max_header_line_bytes} bytes")
        if self._header_count > self.limits.max_headers:
            raise HeadRefused(431, "too_many_headers", f"more than {self.limits.max_headers} header lines")
        if name.lower() == b"host":
            self._hosts += 1
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        if self.parser.get_http_version() == "1.1" and self._hosts != 1:
            raise HeadRefused(400, "missing_host" if self._hosts == 0 else "invalid_host",
                              "an HTTP/1.1 request needs exactly one Host header")
        self._cancel_head_timer()
        self._awaiting_head = False
        self._body_left, self._body_pending = self._declared_body()
        before = self.cycle
        super().on_headers_complete()  # creates the cycle; starts it (and the body clock) unless one runs
        if self.cycle is not before:
            self._unanswered.append(self.cycle)

    def _declared_body(self) -> tuple[int | None, bool]:
        """(Content-Length, whether a body follows) from the headers the parser accepted."""
        length: int | None = 0
        for name, value in self.headers:
            if name == b"transfer-encoding":
                return None, True
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = 0
        return length, bool(length)

    def on_body(self, body: bytes) -> None:
        if self._body_left is not None:
            self._body_left -= len(body)
        self._body_bytes += len(body)
        super().on_body(body)

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self._awaiting_head = self._completed_in_piece = True
        self._head_exact = True
        self._inexact_bytes = 0
        self._began = False
        self._body_pending = False
        self._body_left = None
        self._head.reset()
        if self._body_timer is not None:
            self._body_timer.cancel()
            self._body_timer = None

    # -- requests and answers ---------------------------------------------------------------

    def _start_asgi_task(self, cycle: RequestResponseCycle, app: Any) -> None:
        super()._start_asgi_task(cycle, app)
        if cycle is self.cycle and self._body_pending:
            self._start_body_clock()

    def on_response_complete(self) -> None:
        super().on_response_complete()  # starts the next pipelined request, if any
        while self._unanswered and self._unanswered[0].response_complete:
            self._unanswered.popleft()
        if self.transport.is_closing() or self._unanswered:
            return
        if self._pending is not None:
            answer, self._pending = self._pending, None
            self._answer_and_linger(answer)
        elif not self._closing:
            self._arm_head_timer()

    def _refuse(self, exc: HeadRefused) -> None:
        """Answer a refused or malformed request: after the answers to the requests before it."""
        self._closing = True
        self._cancel_head_timer()
        log.debug("request refused: %d %s: %s", exc.status, exc.code, exc.message)
        answer = error_response(exc.status, exc.code, exc.message, default_headers=self.server_state.default_headers)
        cycle = self.cycle
        if not self._awaiting_head and cycle is not None:  # the bad bytes were in this request's body
            if any(c is cycle for c, _ in self.pipeline):  # not started: answered after those before it
                self.pipeline = deque((c, a) for c, a in self.pipeline if c is not cycle)
                self._unanswered = deque(c for c in self._unanswered if c is not cycle)
            elif cycle.response_started:  # its answer is being written: finish it, then close
                cycle.keep_alive = False
                return
            else:  # it runs and waits for its body: it ends as if the client went away
                cycle.disconnected = True
                cycle.message_event.set()
                self._unanswered = deque(c for c in self._unanswered if c is not cycle)
        if self._unanswered:
            self._pending = answer
        else:
            self._answer_and_linger(answer)

    def _answer_and_linger(self, answer: bytes) -> None:
        self.transport.write(answer)
        if self.transport.can_write_eof():
            self.transport.write_eof()
            self._linger_timer = self.loop.call_later(LINGER_S, self.transport.close)
        else:
            self.transport.close()

    def _drop(self, n: int) -> None:
        self._dropped += n
        if self._dropped > LINGER_BYTES and not self.transport.is_closing():
            self.transport.close()

    # -- deadlines --------------------------------------------------------------------------

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self.limits.header_timeout_s, self._on_head_deadline)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _on_head_deadline(self) -> None:
        self._head_timer = None
        if self._closing or not self._awaiting_head or self._unanswered or self.transport.is_closing():
            return
        self._closing = True
        if self._head.total > 0 or not self._head_exact or self._began:
            log.debug("request head not complete after %.1f s: 408", self.limits.header_timeout_s)
            self.transport.write(error_response(
                408, "request_timeout", f"the request line and headers did not arrive within "
                f"{self.limits.header_timeout_s:g} s", default_headers=self.server_state.default_headers))
        self.transport.close()

    def _start_body_clock(self) -> None:
        self._body_since = time.monotonic()
        self._body_bytes = 0
        self._body_paused0 = self.flow.paused_s() if isinstance(self.flow, TimedFlowControl) else 0.0
        self._body_timer = self.loop.call_later(self.limits.body_timeout_s, self._on_body_deadline)

    def body_deadline(self) -> float:
        """The current body's deadline (time.monotonic()), given the bytes that came so far."""
        lim = self.limits
        paused = (self.flow.paused_s() if isinstance(self.flow, TimedFlowControl) else 0.0) - self._body_paused0
        return self._body_since + lim.body_timeout_s + self._body_bytes / lim.body_min_rate_bytes_s + paused

    def _on_body_deadline(self) -> None:
        self._body_timer = None
        if not self._body_pending or self._closing or self.transport.is_closing():
            return
        left = self.body_deadline() - time.monotonic()
        if left > 0 and math.isfinite(left):
            self._body_timer = self.loop.call_later(left, self._on_body_deadline)
            return
        cycle = self.cycle
        if cycle.response_started and not cycle.response_complete:
            cycle.keep_alive = False  # finish the answer under way, then close
            return
        self._closing = True
        if not cycle.response_started:
            log.debug("request body slower than %d B/s: 408", self.limits.body_min_rate_bytes_s)
            cycle.disconnected = True
            cycle.message_event.set()
            self.transport.write(error_response(
                408, "request_timeout", f"the request body came slower than {self.limits.body_min_rate_bytes_s} "
                f"bytes/s after its first {self.limits.body_timeout_s:g} s",
                default_headers=self.server_state.default_headers))
        self.transport.close()


def limited_protocol(limits: HttpLimits) -> type[LimitedHttpProtocol]:
    """The protocol class for one server (uvicorn.Config(http=...)): `limits`, and its own count of open
    connections."""
    attrs: dict[str, Any] = {"limits": limits, "admitted": set()}
    return type("LimitedHttpProtocol", (LimitedHttpProtocol,), attrs)
