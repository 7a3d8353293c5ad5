"""Hostile and malformed request heads, each with the answer the HTTP edge gives it (service/http_protocol.py):
used by the protocol's unit tests and by the reliability suite against a server process."""

from __future__ import annotations

HEAD = b"GET / HTTP/1.1\r\nHost: t\r\n"


def many_headers(n: int, value: bytes = b"x") -> bytes:
    return b"".join(b"H%d: %s\r\n" % (i, value) for i in range(n))


HOSTILE_HEADS: list[tuple[str, bytes, int, str]] = [  # (what, bytes, status, code)
    ("request line over 8 KiB", b"GET /" + b"a" * 9000 + b" HTTP/1.1\r\nHost: t\r\n\r\n", 414,
     "request_line_too_long"),
    ("1 MiB URL", b"GET /" + b"a" * (1 << 20) + b" HTTP/1.1\r\nHost: t\r\n\r\n", 414, "request_line_too_long"),
    ("header line over 8 KiB", HEAD + b"X: " + b"v" * 8200 + b"\r\n\r\n", 431, "header_too_large"),
    ("1 MiB header line", HEAD + b"X: " + b"v" * (1 << 20) + b"\r\n\r\n", 431, "header_too_large"),
    ("16 MiB header line", HEAD + b"X: " + b"v" * (16 << 20) + b"\r\n\r\n", 431, "header_too_large"),
    ("1 MiB header name", HEAD + b"X" * (1 << 20) + b": v\r\n\r\n", 431, "header_too_large"),
    ("101 headers", HEAD + many_headers(100) + b"\r\n", 431, "too_many_headers"),
    ("10,000 headers", HEAD + many_headers(10_000) + b"\r\n", 431, "too_many_headers"),
    ("head over 64 KiB in 9 lines of 8,000 bytes", HEAD + many_headers(9, b"v" * 8000) + b"\r\n", 431,
     "header_too_large"),
    ("HTTP/1.1 without Host", b"GET / HTTP/1.1\r\n\r\n", 400, "missing_host"),
    ("two Host headers", b"GET / HTTP/1.1\r\nHost: a\r\nHost: b\r\n\r\n", 400, "invalid_host"),
    ("Content-Length, then Transfer-Encoding", b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Length: 4\r\n"
     b"Transfer-Encoding: chunked\r\n\r\n0\r\n\r\n", 400, "invalid_http"),
    ("Transfer-Encoding, then Content-Length", b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nTransfer-Encoding: chunked\r\n"
     b"Content-Length: 4\r\n\r\n0\r\n\r\n", 400, "invalid_http"),
    ("two Content-Lengths", b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nContent-Length: 4\r\nContent-Length: 5\r\n\r\n"
     b"abcde", 400, "invalid_http"),
    ("NUL in a header", HEAD + b"X: a\x00b\r\n\r\n", 400, "invalid_http"),
    ("bare LF line ends", b"GET / HTTP/1.1\nHost: t\n\n", 400, "invalid_http"),
    ("bad chunk size", b"POST /v1/poses HTTP/1.1\r\nHost: t\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n", 400,
     "invalid_http"),
]
BODY_ERRORS = {"bad chunk size"}
"""Cases whose head is valid: the request reaches the app, and its bad body then ends it."""
