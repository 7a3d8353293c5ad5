"""A server in its own process on free 127.0.0.1 ports (`python -m service`, or the stub-engine server),
with what the reliability checks read from the outside: readiness, /metrics, RSS and peak RSS.

Memory is read from /proc/<pid>/status (VmRSS, VmHWM); `reset_peak()` writes 5 to
/proc/<pid>/clear_refs, which resets VmHWM to the current RSS (Linux >= 4.0).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from tests.service.test_signals import free_port, gauge

REPO = Path(__file__).resolve().parents[2]
MIB = 1024 * 1024


class ServiceProcess:
    """Start with `start()`; REST at `http_url`, gRPC at `grpc_target`; `stop()` sends SIGTERM and waits."""

    def __init__(self, log_path: Path, env: dict[str, Any], module: str = "service") -> None:
        self.http_port, self.grpc_port = free_port(), free_port()
        self.log_path = log_path
        self.module = module
        self.env = {**os.environ, "PVIT6D_HOST": "127.0.0.1", "PVIT6D_HTTP_PORT": str(self.http_port),
                    "PVIT6D_GRPC_PORT": str(self.grpc_port), "PVIT6D_DEVICE": "cpu", "PVIT6D_PRECISION": "fp32",
                    "PVIT6D_TORCH_THREADS": "1", "PVIT6D_LOG_LEVEL": "warning", "PYTHONPATH": str(REPO),
                    **{k: str(v) for k, v in env.items()}}
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def start(self, wait_ready: bool = True, timeout: float = 120.0) -> ServiceProcess:
        with open(self.log_path, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", self.module], cwd=REPO, env=self.env, stdout=out,
                                         stderr=subprocess.STDOUT)
        if wait_ready:
            self.wait_ready(timeout)
        return self

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.http_url + "/healthz/ready", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"the server did not become ready:\n{self.log()}")
            time.sleep(0.1)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.is_file() else ""

    def gauge(self, name: str) -> float:
        return gauge(self.http_url, name)

    def _status(self, field: str) -> int:
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
        raise RuntimeError(f"{field} not in /proc/{self.pid}/status")

    def rss(self) -> int:
        """Resident set size, bytes."""
        return self._status("VmRSS")

    def peak_rss(self) -> int:
        """Peak resident set size since start or the last reset_peak(), bytes."""
        return self._status("VmHWM")

    def reset_peak(self) -> None:
        Path(f"/proc/{self.pid}/clear_refs").write_text("5")

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def wait(self, timeout: float) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout=timeout)

    def stop(self, timeout: float = 60.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode
