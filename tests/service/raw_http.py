"""Raw-socket HTTP for the body-limit tests: send only headers, read the JSON error answer."""

from __future__ import annotations

import socket


def post_headers_only(port: int, content_length: int, host: str = "t") -> str:
    """POST /v1/poses declaring `content_length` bytes but sending none; the answer up to the end of its
    JSON error body (`}}`) or the connection's close, decoded as latin-1."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(f"POST /v1/poses HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
                     f"Content-Length: {content_length}\r\n\r\n".encode())
        answer = b""
        while b"}}" not in answer:
            chunk = sock.recv(65536)
            if not chunk:
                break
            answer += chunk
    return answer.decode("latin-1")
