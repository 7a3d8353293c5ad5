"""The figures of the reliability suite: each test records what it measured; RELIABILITY.md is rendered
from the last run's file, so no figure in it is typed by hand.

Tests call `figures.record(key, measured=..., passed=...)` (the `figures` fixture) before asserting,
so a failing check still leaves its figure. The file (JSON, one entry per key, merged across runs so
a partial run updates only its rows) is `$PVIT6D_RELIABILITY_FIGURES` or build/reliability/figures.json.

    python -m tests.reliability.figures                 # print the table
    python -m tests.reliability.figures --write RELIABILITY.md
    python -m tests.reliability.figures --write RELIABILITY.md --keep-earlier   # after a partial run
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
DEFAULT_PATH = REPO / "build" / "reliability" / "figures.json"

# key -> (check, target); the table lists them in this order.
ROWS: dict[str, tuple[str, str]] = {
    "malformed_rest": ("Malformed inputs, REST", ">= 30 kinds, >= 600 cases, each its documented code; no 5xx; "
                       "a valid request after every 50 succeeds; health good; RSS growth < 50 MiB"),
    "malformed_grpc": ("Malformed inputs, gRPC", ">= 30 kinds, >= 600 cases, each its documented code; no "
                       "INTERNAL/UNKNOWN; a valid request after every 50 succeeds; health good; RSS growth < 50 MiB"),
    "body_limit_rest": ("Body size limit, REST", "limit-1 and limit: 200; limit+1: 413 body_too_large (declared and "
                        "chunked)"),
    "body_limit_grpc": ("Message size limit, gRPC", "limit-1 and limit: OK; limit+1: RESOURCE_EXHAUSTED"),
    "huge_body": ("Huge body", "refused before it is read or decoded (answer without the body sent; server RSS "
                  "growth far below the body size)"),
    "image_bombs": ("Image bombs", "each the documented 4xx (palette/alpha/grey: accepted, converted); never decoded "
                    "over the pixel cap; peak memory growth <= 64 MiB for the set"),
    "back_pressure": ("Back-pressure", "B executing + Q queued + 10 more: exactly 10 immediate rejections, then all "
                      "B+Q succeed"),
    "overload": ("Overload, 3x capacity, REST + gRPC", "every request answered (success or overload); 0 connection "
                 "errors / time-outs; rejections p99 <= 20 ms; goodput >= 0.9x capacity; queue 0 within 2 s"),
    "deadlines": ("Deadlines and cancellation", "expired or cancelled RoIs never reach the engine (engine counter)"),
    "batch_failures": ("Worker exception every 10th batch", "exactly those batches' requests fail; the rest succeed"),
    "watchdog": ("Hung batch", "trips the watchdog: its requests fail, the service reports not live"),
    "sigterm": ("SIGTERM under load", "readiness drops within 1 s; every accepted request answered correctly; exit 0 "
                "within the drain timeout"),
    "sigint": ("SIGINT under load", "readiness drops within 1 s; every accepted request answered correctly; exit 0 "
               "within the drain timeout"),
    "auth": ("Auth on", "missing/malformed/wrong/oversized tokens: 401 / UNAUTHENTICATED (REST: 431 for a header "
             "line over 8 KiB); token never in logs; health open"),
    "tls": ("TLS and mutual TLS", "good certificates work; a client certificate from another CA fails; no plaintext "
            "fallback"),
    "schemathesis": ("OpenAPI fuzzing (schemathesis)", ">= 200 examples per operation, no server error"),
    "batcher_state_machine": ("Batcher state machine (hypothesis)", "no lost, duplicated or misrouted RoI"),
    "malicious_pickle": ("Checkpoint with a malicious pickle", "never executed; the service stays not ready"),
    "checksum_mismatch": ("Checkpoint checksum mismatch", "service not ready, one clear log line"),
    "calibration_tampered": ("Calibration edited after it was checksummed", "service not ready, one clear log "
                             "line; the untouched calibration serves"),
    "slowloris": ("Trickling connections (slowloris), REST", "hundreds, then thousands of connections trickling a "
                  "request head: every one closed by the server within the head deadline + 1 s; a good client's "
                  "requests p99 < 1 s meanwhile; the server's open sockets back to their baseline"),
    "slow_body": ("Slow request bodies, REST", "every body below the least rate closed with a 408 within its deadline "
                  "+ 1 s"),
    "hostile_heads": ("Oversized, countless and malformed headers, REST", "each answered 4xx or closed, never 200; "
                      "the server stays ready"),
    "smuggling": ("Request smuggling (Content-Length with Transfer-Encoding), REST", "400 or closed, the request "
                  "hidden behind never answered"),
    "pipelining": ("Pipelining: valid requests, then garbage, on one connection", "every valid request answered, "
                   "before the 400"),
    "parser_choice": ("HTTP parser: plain uvicorn (h11, httptools) against the service", "the service refuses each "
                      "request (4xx, never 200); the plain parsers are recorded beside it"),
    "connection_caps": ("Connection caps (REST connections, gRPC connections, gRPC streams per connection)",
                        "enforced exactly at their setting: that many admitted, the next refused (REST 503 + "
                        "Retry-After, gRPC connection closed, stream waits), admitted again once one closes"),
    "idle_grpc_streams": ("Idle gRPC streams", "hundreds of streams open without a frame: good calls keep working "
                          "(p99 < 1 s); RSS growth < 64 MiB; released when closed"),
    "slow_stream_consumer": ("A slow StreamPoses consumer", "the server works at most a bounded number of frames "
                             "ahead of what the client reads; its memory bounded; other clients served"),
    "edge_soak": ("Soak: good traffic beside hostile clients", "minutes of REST + gRPC calls beside trickling, "
                  "oversized and malformed clients: every good call succeeds; RSS sampled, growth < 32 MiB; "
                  "sockets back to their baseline"),
    "nagle": ("REST answers on a keep-alive connection (regression: Nagle + delayed ACK)", "median < 20 ms"),
    "gc_freeze": ("Full-GC stalls (regression)", "start-up objects frozen out of the collector once ready"),
}


EDGE_NOTES = [
    "## The HTTP edge: how it is built",
    "",
    "REST is served by uvicorn's httptools protocol with a small class around it, service/http_protocol.py (the",
    "head's limits in service/http_head.py), given to uvicorn as `Config(http=...)`. The row \"HTTP parser\"",
    "sends the same requests to plain uvicorn with each of its parsers and to the service: httptools alone",
    "refuses Content-Length with Transfer-Encoding (both orders) but answers a 1 MiB header line and a",
    "request without Host 200 and has no deadline for a request's head; h11 alone refuses those, but reads a",
    "Content-Length + Transfer-Encoding request by its chunked body and keeps the connection, so the request",
    "hidden behind it is served. The parser stays httptools, and the class adds what it lacks: the head",
    "deadline that trickled bytes do not reset, the body's least rate, the head's limits counted on the raw",
    "bytes before the parser keeps any of them, the Host check, answers to pipelined requests before a",
    "refusal, and the cap on open connections. Another ASGI server was not measured: it would replace the",
    "serving stack every other row measures. gRPC's caps are grpc core's own channel arguments",
    "(`grpc.max_allowed_incoming_connections`: a connection over the cap is closed at accept;",
    "`grpc.max_concurrent_streams`: announced in HTTP/2 SETTINGS, so clients queue the calls beyond it);",
    "a server interceptor sees calls, not connections, so it could not refuse one at accept. BDP probing is off",
    "(PVIT6D_GRPC_BDP_PROBE): with it, gRPC grew a stream's receive window so that a client could park about",
    "4 MiB of frames per stream in the server.",
]


class FigureStore:
    """Collects this run's figures and merges them into the JSON file at the end of the session."""

    def __init__(self, path: Path, quick: bool) -> None:
        self.path = path
        self.quick = quick
        self.entries: dict[str, dict[str, Any]] = {}

    def record(self, key: str, measured: str, passed: bool, **numbers: Any) -> None:
        if key not in ROWS:
            raise KeyError(f"unknown reliability figure {key!r}; add it to ROWS in {__file__}")
        self.entries[key] = {"measured": measured, "passed": bool(passed), "numbers": numbers, "quick": self.quick,
                             "when": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                             "load_avg": os.getloadavg()[0]}

    def write(self) -> None:
        if not self.entries:
            return
        data = load(self.path)
        data["figures"].update(self.entries)
        data["machine"] = machine()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(data, indent=1) + "\n")


def load(path: Path) -> dict[str, Any]:
    if path.is_file():
        return json.loads(path.read_text())
    return {"figures": {}, "machine": {}}


def machine() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cores": len(os.sched_getaffinity(0)), "cpu": cpu, "python": platform.python_version()}


def earlier_rows(markdown: str) -> dict[str, str]:
    """The table rows of an earlier RELIABILITY.md by check name (the first column)."""
    rows = {}
    for line in markdown.splitlines():
        cells = line.split(" | ")
        if line.startswith("| ") and len(cells) >= 5 and cells[0][2:] not in ("check", "---"):
            rows[cells[0][2:]] = line
    return rows


def render(data: dict[str, Any], earlier: str | None = None) -> str:
    """RELIABILITY.md: one table, each check with its target and the figure of the last run. With `earlier` (the
    previous RELIABILITY.md), a check the figures file has no entry for keeps its earlier row, marked so."""
    m = data.get("machine", {})
    figs = data["figures"]
    lines = [
        "# Reliability",
        "",
        "Generated by `python -m tests.reliability.figures --write RELIABILITY.md` from the figures the",
        "reliability suite (`pytest -m reliability tests/reliability`, run by `.ci/run`) recorded on its last",
        f"run. Machine: {m.get('cores', '?')} cores, {m.get('cpu', '?')}, shared with other jobs (load average",
        "at the time of each figure in the last column). Timing-sensitive checks use a stub engine of fixed",
        "service time (tests/service/stub_estimator.py); the others the real model (a small random-weight",
        "checkpoint). Rows marked *quick* ran with PVIT6D_RELIABILITY_QUICK=1 (shorter durations).",
        "",
        "| check | target | measured on the last run | result | load avg |",
        "|---|---|---|---|---|",
    ]
    keys = list(ROWS) + [k for k in figs if k not in ROWS]
    kept = earlier_rows(earlier) if earlier else {}
    kept_checks = []
    for key in keys:
        check, target = ROWS.get(key, (key, ""))
        f = figs.get(key)
        if f is None and check in kept and " | not run | " not in kept[check]:
            cells = kept[check].split(" | ")
            cells[1], cells[3] = target, cells[3].replace(" (earlier run)", "") + " (earlier run)"
            lines.append(" | ".join(cells))
            kept_checks.append(check)
            continue
        if f is None:
            lines.append(f"| {check} | {target} | not run | - | - |")
            continue
        result = ("pass" if f["passed"] else "**FAIL**") + (" (quick)" if f.get("quick") else "")
        lines.append(f"| {check} | {target} | {f['measured']} | {result} | {f.get('load_avg', 0):.1f} |")
    when = sorted(f["when"] for f in figs.values()) if figs else []
    if when:
        lines += ["", f"Figures recorded between {when[0]} and {when[-1]} (UTC)."]
    if kept_checks:
        lines += ["", f"Rows marked *earlier run* ({len(kept_checks)}) are kept from the RELIABILITY.md before, "
                  "from an earlier run whose figures file is gone (`--keep-earlier`); the time range above is of "
                  "the others."]
    lines += ["", *EDGE_NOTES]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render RELIABILITY.md from the reliability suite's figures.")
    parser.add_argument("--figures", type=Path, default=Path(os.environ.get("PVIT6D_RELIABILITY_FIGURES",
                                                                            DEFAULT_PATH)))
    parser.add_argument("--write", type=Path, default=None, help="write the Markdown here (default: print it)")
    parser.add_argument("--keep-earlier", action="store_true", help="keep the rows of the file written to (or "
                        "RELIABILITY.md) for checks the figures file has no entry for")
    args = parser.parse_args(argv)
    if not args.figures.is_file():
        parser.error(f"no figures at {args.figures}: run `pytest -m reliability tests/reliability` first")
    earlier_path = args.write or REPO / "RELIABILITY.md"
    earlier = earlier_path.read_text() if args.keep_earlier and earlier_path.is_file() else None
    text = render(load(args.figures), earlier)
    if args.write:
        args.write.write_text(text)
        print(f"wrote {args.write}")
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
