"""The request-head scanner (service/http_head.py): where a head ends, and each limit at its edge, whatever
the pieces the bytes arrive in."""

from __future__ import annotations

import random

import pytest

from service.http_head import HeadRefused, HeadScanner

LINE, HEADER_LINE, HEAD, HEADERS = 64, 48, 400, 5


def scanner() -> HeadScanner:
    return HeadScanner(LINE, HEADER_LINE, HEAD, HEADERS)


def scan_in_pieces(data: bytes, size: int) -> tuple[int, HeadScanner]:
    """Scan `data` in pieces of `size` bytes: (bytes of the head, the scanner); raises HeadRefused."""
    s, taken = scanner(), 0
    for i in range(0, len(data), size):
        n = s.scan(data[i:i + size])
        taken += n
        if s.ended:
            break
    return taken, s


def head(target: str = "/", headers: list[str] | None = None) -> bytes:
    lines = [f"GET {target} HTTP/1.1", *(headers if headers is not None else ["Host: t"])]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def refusal(data: bytes, size: int) -> tuple[int, str] | None:
    try:
        scan_in_pieces(data, size)
    except HeadRefused as exc:
        return exc.status, exc.code
    return None


@pytest.mark.parametrize("size", [1, 2, 3, 7, 64, 10_000])
def test_the_head_ends_at_its_first_empty_line_whatever_the_pieces(size):
    data = head() + b"BODY\r\n\r\nMORE"
    taken, s = scan_in_pieces(data, size)
    assert taken == len(head()) and s.ended and s.total == len(head())


@pytest.mark.parametrize("size", [1, 5, 10_000])
def test_empty_lines_before_the_request_line_are_skipped_but_counted(size):
    data = b"\r\n\r\n" + head()
    taken, s = scan_in_pieces(data, size)
    assert taken == len(data) and s.ended


@pytest.mark.parametrize("size", [1, 3, 10_000])
def test_each_limit_holds_at_its_edge_and_refuses_one_byte_more(size):
    fixed = len("GET  HTTP/1.1")
    assert refusal(head("/" + "a" * (LINE - fixed - 1)), size) is None
    assert refusal(head("/" + "a" * (LINE - fixed)), size) == (414, "request_line_too_long")
    value = "v" * (HEADER_LINE - len("X: "))
    assert refusal(head(headers=["Host: t", "X: " + value]), size) is None
    assert refusal(head(headers=["Host: t", "X: " + value + "v"]), size) == (431, "header_too_large")
    assert refusal(head(headers=[f"H{i}: x" for i in range(HEADERS)]), size) is None
    assert refusal(head(headers=[f"H{i}: x" for i in range(HEADERS + 1)]), size) == (431, "too_many_headers")


def test_the_head_in_all_holds_at_its_edge():
    def wide() -> HeadScanner:  # header lines may be as long as the head: only its total limits
        return HeadScanner(LINE, HEAD, HEAD, HEADERS)

    lines = ["Host: t", "X: "]
    lines[-1] += "v" * (HEAD - len(head(headers=lines)))
    assert len(head(headers=lines)) == HEAD
    s = wide()
    assert s.scan(head(headers=lines)) == HEAD and s.ended
    lines[-1] += "v"
    with pytest.raises(HeadRefused) as info:
        wide().scan(head(headers=lines))
    assert (info.value.status, info.value.code) == (431, "header_too_large")


def test_an_unending_line_is_refused_once_it_passes_its_limit_not_at_its_end():
    s = scanner()
    s.scan(b"GET / HTTP/1.1\r\nHost: t\r\nX: ")
    with pytest.raises(HeadRefused):
        for _ in range(HEADER_LINE):
            s.scan(b"v")
    assert s.total == len(b"GET / HTTP/1.1\r\nHost: t\r\n") + HEADER_LINE + 2  # content limit+1, and a CR's room


def test_a_cr_split_from_its_lf_is_not_counted_as_content():
    s = scanner()
    line = "X: " + "v" * (HEADER_LINE - 3)
    s.scan(f"GET / HTTP/1.1\r\n{line}\r".encode())
    assert s.scan(b"\n\r\n") == 3 and s.ended


def test_a_whole_head_read_at_once_is_judged_as_when_read_byte_by_byte():
    """The at-once path (a whole head in one piece) and the line-by-line path agree, at and around every limit."""
    rng = random.Random(25)
    for _ in range(400):
        target = "/" + "a" * rng.choice([0, 10, LINE - 16, LINE - 15, LINE - 14, LINE])
        lines = ["X: " + "v" * rng.choice([1, HEADER_LINE - 4, HEADER_LINE - 3, HEADER_LINE - 2])
                 for _ in range(rng.choice([0, 1, HEADERS - 1, HEADERS, HEADERS + 1]))]
        data = head(target, lines) + b"BODY"
        outcomes = []
        for size in (len(data), 1):
            try:
                taken, s = scan_in_pieces(data, size)
                outcomes.append((taken, s.total))
            except HeadRefused as exc:
                outcomes.append((exc.status, exc.code))
        assert outcomes[0] == outcomes[1], (len(target), [len(x) for x in lines], outcomes)
