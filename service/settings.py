"""Service settings: environment variables with prefix PVIT6D_, read once at start and passed down.

`load_settings(**overrides)` builds a `ServiceSettings` from the environment (PVIT6D_HTTP_PORT=8000,
...) with keyword overrides on top (the `pvit6d serve` flags), and turns every validation problem
into one `SettingsError` that names each variable, what was wrong and what is expected. Nothing here
runs at import time: there is no module-level settings object.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

ENV_PREFIX = "PVIT6D_"
MIB = 1024 * 1024


class SettingsError(ValueError):
    """Invalid service settings; the message lists every offending PVIT6D_ variable."""


class ServiceSettings(BaseSettings):
    """Everything the server can be told. Units are in the names (_ms, _s, _bytes)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True)

    # -- model and device ---------------------------------------------------------------------
    checkpoint: Path | None = Field(None, description="checkpoint folder (model.json + model.safetensors); "
                                    "unset: the bundled default model")
    device: str = Field("auto", description="'auto' (CUDA if present, else CPU), 'cpu', 'cuda', 'cuda:N'")
    precision: Literal["auto", "fp32", "bf16"] = Field("auto", description="'auto': bf16 where the device "
                                                       "supports it, else fp32")
    torch_threads: int = Field(0, ge=0, description="intra-op CPU threads for torch; 0: one per usable core")
    preprocess_workers: int = Field(2, ge=1, le=64, description="threads decoding images and cropping RoIs "
                                    "(CPU device) off the event loop")
    warmup_batch_sizes: Annotated[tuple[int, ...], NoDecode] = Field(
        (1, 8), description="batch sizes run once before readiness ('1,8' or '[1, 8]')")

    # -- listeners ----------------------------------------------------------------------------
    host: str = Field("0.0.0.0", description="address both servers bind to")
    http_port: int = Field(8000, ge=0, le=65535, description="REST port (0: any free port)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port (0: any free port)")

    # -- batching -----------------------------------------------------------------------------
    max_batch_rois: int = Field(32, ge=1, le=4096, description="most crops in one forward pass (a detection "
                                "at V views is V crops; a single larger RoI still goes alone)")
    max_wait_ms: float = Field(5.0, ge=0.0, le=10_000.0, description="longest time the oldest queued RoI "
                               "waits for a batch to fill")
    max_queue_rois: int = Field(256, ge=1, description="crops (detections x views) admitted but not yet on "
                                "the device; beyond it requests are rejected at once (503 / RESOURCE_EXHAUSTED)")
    retry_after_s: int = Field(1, ge=0, le=3600, description="Retry-After of overload answers")
    watchdog_s: float = Field(60.0, gt=0.0, description="a batch running longer fails its requests and marks "
                              "the service not live")

    # -- results ------------------------------------------------------------------------------
    box_fit: bool = Field(True, description="move each translation toward the one that makes the projected "
                          "object fit its detection box (pvit6d/geometry/box_fit.py); turn off for loose boxes")
    views: int = Field(1, description="test-time views: crops per detection whose poses are "
                                       "combined (pvit6d/geometry/crop_views.py); a detection counts "
                                       "as V crops against max_batch_rois and max_queue_rois")
    min_confidence: float | Literal["auto", "calibrated"] = Field(
        "auto", description="default threshold: a number in [0, 1] for every object, 'calibrated' for the "
        "model's per-object thresholds (pvit6d/calibration.py), 'auto': 'calibrated' when the model carries a "
        "calibration, else 0 (resolved when the model is loaded, service/thresholds.py); a request may set "
        "its own min_confidence or min_precision")
    min_precision: float | None = Field(None, gt=0.0, lt=1.0, description="which stored calibration applies "
                                        "by default (its promised precision); unset: the highest the model "
                                        "carries. One the model does not carry fails the model load")

    # -- limits -------------------------------------------------------------------------------
    max_body_bytes: int = Field(16 * MIB, ge=1024, description="largest REST request body")
    grpc_max_message_bytes: int = Field(16 * MIB, ge=1024, description="largest gRPC message, each way")
    max_image_pixels: int = Field(25_000_000, ge=1, description="largest width * height, read from the "
                                  "image header before decoding")
    max_detections: int = Field(100, ge=1, description="most detections in one request")

    # -- the HTTP edge (service/http_protocol.py) and gRPC connections ---------------------------
    header_timeout_s: float = Field(10.0, gt=0.0, le=3600.0, description="a request's line and headers must "
                                    "arrive within this long of the connection's start or of the previous "
                                    "answer's end (not reset by each byte): 408 and closed; an idle kept-alive "
                                    "connection is closed then")
    body_timeout_s: float = Field(10.0, gt=0.0, le=3600.0, description="a request body may take this long plus "
                                  "1 s for every body_min_rate_bytes_s bytes received: 408 and closed")
    body_min_rate_bytes_s: int = Field(16384, ge=1, description="the slowest request body accepted (after "
                                       "body_timeout_s), bytes per second")
    max_request_line_bytes: int = Field(8192, ge=256, description="longest request line (method, URL, "
                                        "version): 414")
    max_header_line_bytes: int = Field(8192, ge=256, description="longest header line (name: value): 431")
    max_header_bytes: int = Field(64 * 1024, ge=1024, description="request line and headers in all: 431")
    max_headers: int = Field(100, ge=1, description="most header lines in one request: 431")
    max_connections: int = Field(4096, ge=1, description="most open REST connections; a new one beyond it is "
                                 "answered 503 with Retry-After and closed")
    grpc_max_connections: int = Field(1024, ge=1, description="most open gRPC connections; a new one beyond it "
                                      "is closed at accept (grpc.max_allowed_incoming_connections)")
    grpc_max_concurrent_streams: int = Field(100, ge=1, description="most concurrent calls (HTTP/2 streams) on "
                                             "one gRPC connection; clients queue the ones beyond it")
    grpc_bdp_probe: bool = Field(False, description="let gRPC grow each stream's receive window to the measured "
                                 "bandwidth-delay product (faster large messages over long-latency links), at the "
                                 "price of up to ~4 MiB of unread frames per stream parked in the server; off: "
                                 "HTTP/2's 64 KiB per stream beyond the message being read")

    # -- security -----------------------------------------------------------------------------
    api_token: SecretStr | None = Field(None, description="bearer token required on /v1/* and on gRPC "
                                        "PoseEstimation (health, metrics and docs stay open)")
    tls_cert: Path | None = Field(None, description="gRPC server certificate chain (PEM)")
    tls_key: Path | None = Field(None, description="gRPC server private key (PEM)")
    tls_client_ca: Path | None = Field(None, description="CA bundle (PEM): gRPC clients must present a "
                                       "certificate it signed (mutual TLS)")
    http_tls: bool = Field(False, description="also serve REST over TLS with tls_cert / tls_key")

    # -- gRPC transport -----------------------------------------------------------------------
    grpc_keepalive_time_s: float = Field(60.0, gt=0.0, description="server pings idle clients this often")
    grpc_keepalive_timeout_s: float = Field(20.0, gt=0.0, description="a ping unanswered this long closes "
                                            "the connection")
    grpc_min_ping_interval_s: float = Field(0.5, ge=0.0, description="clients may ping this often, also "
                                            "without active calls (gRPC clients ping at most every 1 s; "
                                            "gRPC's own default is 5 min)")
    grpc_max_connection_age_s: float = Field(0.0, ge=0.0, description="close a client connection (HTTP/2 "
                                             "GOAWAY) after this long, so that clients reconnect and spread "
                                             "over new replicas; 0: never")
    grpc_max_connection_age_grace_s: float = Field(30.0, ge=0.0, description="calls still running when a "
                                                   "connection reaches its age get this long to finish")
    grpc_max_stream_frames_in_flight: int = Field(8, ge=1, le=1024, description="frames of one StreamPoses "
                                                  "call processed at the same time")

    # -- lifecycle ----------------------------------------------------------------------------
    drain_timeout_s: float = Field(30.0, ge=0.0, description="on SIGTERM/SIGINT, longest wait for accepted "
                                   "requests before exit")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    access_log: bool = Field(False, description="uvicorn access log (one line per HTTP request)")

    @field_validator("warmup_batch_sizes", mode="before")
    @classmethod
    def _parse_sizes(cls, v: Any) -> Any:
        if isinstance(v, str):  # PVIT6D_WARMUP_BATCH_SIZES=1,8 as well as the JSON form [1, 8]
            items = v.strip().removeprefix("[").removesuffix("]").split(",")
            try:
                return tuple(int(x) for x in items if x.strip())
            except ValueError:
                raise ValueError("expected comma-separated batch sizes such as 1,8") from None
        if isinstance(v, int):
            return (v,)
        return v

    @field_validator("warmup_batch_sizes")
    @classmethod
    def _check_sizes(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(n < 1 for n in v):
            raise ValueError(f"batch sizes must be >= 1, got {list(v)}")
        return v

    @field_validator("views")
    @classmethod
    def _check_views(cls, v: int) -> int:
        from pvit6d.geometry.crop_views import VIEW_COUNTS

        if v not in VIEW_COUNTS:
            raise ValueError(f"must be one of {', '.join(map(str, VIEW_COUNTS))} (crops per detection), got {v}")
        return v

    @field_validator("min_confidence", mode="before")
    @classmethod
    def _parse_min_confidence(cls, v: Any) -> Any:
        expected = "expected a number in [0, 1], 'calibrated' or 'auto'"
        if isinstance(v, str):
            if v.strip().lower() in ("auto", "calibrated"):
                return v.strip().lower()
            try:
                v = float(v)
            except ValueError:
                raise ValueError(expected) from None
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise ValueError(expected)
        return float(v)

    @field_validator("device")
    @classmethod
    def _check_device(cls, v: str) -> str:
        base = v.split(":", 1)[0]
        if base not in ("auto", "cpu", "cuda") or (base == "auto" and v != "auto"):
            raise ValueError(f"expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {v!r}")
        if ":" in v and not v.split(":", 1)[1].isdigit():
            raise ValueError(f"expected 'cuda:N' with N a device number, got {v!r}")
        return v

    @field_validator("tls_cert", "tls_key", "tls_client_ca")
    @classmethod
    def _check_file(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"file not found: {v}")
        return v

    @field_validator("checkpoint")
    @classmethod
    def _check_checkpoint(cls, v: Path | None) -> Path | None:
        if v is not None and not (v.is_file() or (v / "model.json").is_file()):
            raise ValueError(f"no checkpoint at {v} (expected a folder holding model.json and model.safetensors)")
        return v

    @field_validator("api_token")
    @classmethod
    def _check_token(cls, v: SecretStr | None) -> SecretStr | None:
        if v is None:
            return None
        token = v.get_secret_value()
        if not token:
            return None  # PVIT6D_API_TOKEN= (empty) means no token
        if len(token) < 16 or any(c.isspace() or not c.isprintable() for c in token) or len(token) > 4096:
            raise ValueError("the token must be 16 to 4096 printable characters without spaces")
        return v

    @model_validator(mode="after")
    def _check_together(self) -> ServiceSettings:
        problems = []
        if (self.tls_cert is None) != (self.tls_key is None):
            problems.append("PVIT6D_TLS_CERT and PVIT6D_TLS_KEY must be set together")
        if self.tls_client_ca is not None and self.tls_cert is None:
            problems.append("PVIT6D_TLS_CLIENT_CA (mutual TLS) needs PVIT6D_TLS_CERT and PVIT6D_TLS_KEY")
        if self.http_tls and self.tls_cert is None:
            problems.append("PVIT6D_HTTP_TLS needs PVIT6D_TLS_CERT and PVIT6D_TLS_KEY")
        if self.http_port == self.grpc_port and self.http_port != 0:
            problems.append(f"PVIT6D_HTTP_PORT and PVIT6D_GRPC_PORT are both {self.http_port}")
        for name in ("max_request_line_bytes", "max_header_line_bytes"):
            if getattr(self, name) > self.max_header_bytes:
                problems.append(f"PVIT6D_{name.upper()} ({getattr(self, name)}) is over PVIT6D_MAX_HEADER_BYTES "
                                f"({self.max_header_bytes}), which holds the request line and every header line")
        token_line = len("Authorization: Bearer ") + len(self.api_token.get_secret_value() if self.api_token else "")
        if self.api_token is not None and token_line > self.max_header_line_bytes:
            problems.append(f"PVIT6D_API_TOKEN makes an Authorization header line of {token_line} bytes, over "
                            f"PVIT6D_MAX_HEADER_LINE_BYTES ({self.max_header_line_bytes})")
        if self.min_precision is not None and isinstance(self.min_confidence, float):
            problems.append(f"PVIT6D_MIN_PRECISION ({self.min_precision:g}) picks calibrated thresholds, but "
                            f"PVIT6D_MIN_CONFIDENCE ({self.min_confidence:g}) sets a global one: unset one of them")
        if self.max_detections * self.views > self.max_queue_rois:
            problems.append(f"PVIT6D_MAX_DETECTIONS ({self.max_detections}) at PVIT6D_VIEWS ({self.views}) is "
                            f"{self.max_detections * self.views} crops, over PVIT6D_MAX_QUEUE_ROIS "
                            f"({self.max_queue_rois}): such a request could never be admitted; raise "
                            f"PVIT6D_MAX_QUEUE_ROIS to {self.max_detections * self.views} or lower "
                            f"PVIT6D_MAX_DETECTIONS to {self.max_queue_rois // self.views}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None


def _describe(error: dict[str, Any]) -> str:
    loc = [str(p) for p in error.get("loc", ())]
    field = loc[0] if loc else ""
    name = f"{ENV_PREFIX}{field.upper()}" if field else "settings"
    msg = str(error.get("msg", "invalid")).removeprefix("Value error, ")
    if field == "api_token" or "input" not in error or not field:
        return f"{name}: {msg}"
    return f"{name}: {msg} (got {error['input']!r})"


def load_settings(**overrides: Any) -> ServiceSettings:
    """Environment (PVIT6D_*) plus keyword overrides (None values ignored) -> validated settings."""
    values = {k: v for k, v in overrides.items() if v is not None}
    try:
        return ServiceSettings(**values)
    except ValidationError as exc:
        lines = [_describe(e) for e in exc.errors()]
        raise SettingsError("invalid service settings:\n  " + "\n  ".join(lines)) from None


def unknown_environment_settings(environ: dict[str, str] | None = None) -> list[str]:
    """PVIT6D_* variables that name no setting (typos), for a start-up warning."""
    environ = dict(os.environ if environ is None else environ)
    known = {f"{ENV_PREFIX}{name.upper()}" for name in ServiceSettings.model_fields}
    known.add(f"{ENV_PREFIX}LMO_DIR")  # the test-data location read by tests/conftest.py
    return sorted(k for k in environ if k.startswith(ENV_PREFIX) and k not in known)
