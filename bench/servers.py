"""Servers the service benchmark starts as subprocesses: `python -m service` and the LitServe peer.

Each runs on 127.0.0.1 on free ports; `start()` waits until its readiness endpoint answers 200,
`stop()` sends SIGTERM (the service drains and exits 0), then kills after a grace period.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A subprocess serving HTTP on `http_port` (and gRPC on `grpc_port` for the service)."""

    def __init__(self, argv: list[str], env: dict[str, str], log_path: Path, ready_path: str, http_port: int,
                 grpc_port: int | None = None) -> None:
        self.argv, self.env, self.log_path, self.ready_path = argv, env, log_path, ready_path
        self.http_port, self.grpc_port = http_port, grpc_port
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def start(self, timeout_s: float = 300.0) -> Server:
        with open(self.log_path, "wb") as out:
            self.proc = subprocess.Popen(self.argv, cwd=REPO, env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.argv[:4]} exited with {self.proc.returncode}:\n{self.log()[-3000:]}")
            try:
                if httpx.get(self.url + self.ready_path, timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"{self.argv[:4]} did not become ready:\n{self.log()[-3000:]}")
            time.sleep(0.2)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.is_file() else ""

    def metrics(self) -> str:
        return httpx.get(self.url + "/metrics", timeout=10).text

    def cpu_seconds(self) -> float:
        """User + system CPU time of the server's whole process group (its workers too), seconds."""
        total = 0.0
        tick = os.sysconf("SC_CLK_TCK")
        for pid in _group_pids(self.pid):
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                total += (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                continue
        return total

    def stop(self, timeout_s: float = 60.0) -> int | None:
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            return self.proc.wait()


def _group_pids(pgid: int) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[2]) == pgid:
                    pids.append(int(entry.name))
            except (OSError, IndexError, ValueError):
                continue
    return pids


def service(checkpoint: Path, log_path: Path, settings: dict[str, Any]) -> Server:
    """`python -m service` with PVIT6D_* settings (names without the prefix, e.g. max_batch_rois=32)."""
    http_port, grpc_port = free_port(), free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO), "PVIT6D_CHECKPOINT": str(checkpoint), "PVIT6D_HOST": "127.0.0.1",
           "PVIT6D_HTTP_PORT": str(http_port), "PVIT6D_GRPC_PORT": str(grpc_port), "PVIT6D_LOG_LEVEL": "warning",
           **{f"PVIT6D_{k.upper()}": str(v) for k, v in settings.items()}}
    return Server([sys.executable, "-m", "service"], env, log_path, "/healthz/ready", http_port, grpc_port)


def litserve(checkpoint: Path, log_path: Path, device: str, precision: str, threads: int, max_batch_rois: int,
             max_wait_ms: float) -> Server:
    port = free_port()
    argv = [sys.executable, str(REPO / "bench" / "litserve_peer.py"), "--checkpoint", str(checkpoint), "--port",
            str(port), "--device", device, "--precision", precision, "--threads", str(threads), "--max-batch-rois",
            str(max_batch_rois), "--max-wait-ms", str(max_wait_ms)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return Server(argv, env, log_path, "/health", port)
