"""The size limits of an HTTP request head, counted on its raw bytes before the parser keeps any of them.

httptools keeps a request's URL and each header line whole, without a limit, until the line ends, so
service/http_protocol.py passes the bytes of each request head through a `HeadScanner` first: it
finds where the head ends (the first empty line after the request line) and refuses the head as
soon as a limit is passed, so the parser is only ever given bytes within the limits.

Limits (line lengths without their CRLF): the request line (414 `request_line_too_long`), each
header line (431 `header_too_large`), the head in all, request line and empty lines included (431
`header_too_large`), and the number of header lines (431 `too_many_headers`). Empty lines before
the request line are skipped, as the parser skips them, but count toward the head's size.
"""

from __future__ import annotations

CR, LF = 13, 10


class HeadRefused(Exception):
    """A request refused at the HTTP edge: its status, a stable code and what was wrong."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message


class HeadScanner:
    """Counts one request head at a time; `reset()` before the next one."""

    def __init__(self, max_request_line_bytes: int, max_header_line_bytes: int, max_head_bytes: int,
                 max_headers: int) -> None:
        self.max_request_line_bytes = max_request_line_bytes
        self.max_header_line_bytes = max_header_line_bytes
        self.max_head_bytes = max_head_bytes
        self.max_headers = max_headers
        self.reset()

    def reset(self) -> None:
        self.total = 0  # bytes of this head so far
        self.ended = False
        self._line = 0  # bytes of the current line so far, its LF included once it came
        self._lines = 0  # lines with content so far: the request line, then header lines
        self._last = 0  # the last byte scanned (a CR before an LF that comes in the next piece)

    @property
    def room(self) -> int:
        """Bytes this head may still grow by."""
        return self.max_head_bytes - self.total

    def scan(self, data: bytes) -> int:
        """How many bytes of `data` belong to the head: up to its ending empty line, or all of them while
        it goes on. Raises HeadRefused as soon as a limit is passed (the bytes past it need not be read)."""
        if self.total == 0 and (taken := self._whole_head(data)):
            return taken
        pos, n = 0, len(data)
        while pos < n:
            nl = data.find(b"\n", pos)
            end = n if nl < 0 else nl + 1
            self._line += end - pos
            self.total += end - pos
            if nl < 0:  # the line goes on: what came is its content, but for a CR that may end it
                self._check_line(self._line - 1)
                self._check_total()
                break
            before = data[nl - 1] if nl > 0 else self._last
            content = self._line - 1 - (1 if before == CR and self._line >= 2 else 0)
            self._line = 0
            pos = end
            if content == 0:
                if self._lines == 0:  # an empty line before the request line: skipped
                    self._check_total()
                    continue
                self._check_total()
                self.ended = True
                self._last = LF
                return end
            self._check_line(content)
            self._lines += 1
            if self._lines - 1 > self.max_headers:
                raise HeadRefused(431, "too_many_headers", f"more than {self.max_headers} header lines")
            self._check_total()
        if n:
            self._last = data[n - 1]
        return n

    def _whole_head(self, data: bytes) -> int:
        """The common case at C speed: a whole head, CRLF lines, within every limit, at the start of `data`: its
        length; 0 to scan it line by line instead (which also says which limit a head passes)."""
        end = data.find(b"\r\n\r\n", 0, self.max_head_bytes)
        if end <= 0 or data.startswith(b"\r\n") or end + 4 > self.max_head_bytes:
            return 0
        lines = data[:end].split(b"\r\n")
        if (len(lines[0]) > self.max_request_line_bytes or len(lines) - 1 > self.max_headers
                or max(map(len, lines[1:]), default=0) > self.max_header_line_bytes):
            return 0
        self.total, self.ended, self._lines, self._last = end + 4, True, len(lines), LF
        return end + 4

    def _check_line(self, content: int) -> None:
        if self._lines == 0:
            if content > self.max_request_line_bytes:
                raise HeadRefused(414, "request_line_too_long",
                                  f"the request line is over {self.max_request_line_bytes} bytes")
        elif content > self.max_header_line_bytes:
            raise HeadRefused(431, "header_too_large", f"a header line is over {self.max_header_line_bytes} bytes")

    def _check_total(self) -> None:
        if self.total > self.max_head_bytes:
            raise HeadRefused(431, "header_too_large",
                              f"the request line and headers are over {self.max_head_bytes} bytes")
