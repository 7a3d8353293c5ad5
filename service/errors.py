"""Service errors and the two transport tables (HTTP status, gRPC status) they map to.

Every failure that reaches a client is a `ServiceError`: a `kind` (which row of the table), a
stable machine-readable `code` (clients branch on it) and a message saying what was wrong. The
transports never invent codes of their own and never send tracebacks.

| kind             | HTTP                | gRPC                | codes                                              |
|------------------|---------------------|---------------------|----------------------------------------------------|
| invalid_input    | 400                 | INVALID_ARGUMENT    | invalid_request, invalid_json, missing_image, ...  |
| too_large        | 413                 | RESOURCE_EXHAUSTED  | body_too_large                                     |
| unauthenticated  | 401                 | UNAUTHENTICATED     | unauthenticated                                    |
| overloaded       | 503 + Retry-After   | RESOURCE_EXHAUSTED  | overloaded                                         |
| unavailable      | 503                 | UNAVAILABLE         | not_ready, shutting_down, engine_hung              |
| deadline         | 504                 | DEADLINE_EXCEEDED   | deadline_exceeded                                  |
| not_found        | 404 / 405           | UNIMPLEMENTED       | not_found, method_not_allowed                      |
| internal         | 500                 | INTERNAL            | internal, inference_failed, inference_timeout      |
"""

from __future__ import annotations

import enum

import grpc

from pvit6d.grpc_stubs import ERROR_CODE_METADATA_KEY


class ErrorKind(str, enum.Enum):
    INVALID_INPUT = "invalid_input"
    TOO_LARGE = "too_large"
    UNAUTHENTICATED = "unauthenticated"
    OVERLOADED = "overloaded"
    UNAVAILABLE = "unavailable"
    DEADLINE = "deadline"
    NOT_FOUND = "not_found"
    INTERNAL = "internal"


HTTP_STATUS: dict[ErrorKind, int] = {
    ErrorKind.INVALID_INPUT: 400,
    ErrorKind.TOO_LARGE: 413,
    ErrorKind.UNAUTHENTICATED: 401,
    ErrorKind.OVERLOADED: 503,
    ErrorKind.UNAVAILABLE: 503,
    ErrorKind.DEADLINE: 504,
    ErrorKind.NOT_FOUND: 404,
    ErrorKind.INTERNAL: 500,
}

GRPC_STATUS: dict[ErrorKind, grpc.StatusCode] = {
    ErrorKind.INVALID_INPUT: grpc.StatusCode.INVALID_ARGUMENT,
    ErrorKind.TOO_LARGE: grpc.StatusCode.RESOURCE_EXHAUSTED,
    ErrorKind.UNAUTHENTICATED: grpc.StatusCode.UNAUTHENTICATED,
    ErrorKind.OVERLOADED: grpc.StatusCode.RESOURCE_EXHAUSTED,
    ErrorKind.UNAVAILABLE: grpc.StatusCode.UNAVAILABLE,
    ErrorKind.DEADLINE: grpc.StatusCode.DEADLINE_EXCEEDED,
    ErrorKind.NOT_FOUND: grpc.StatusCode.UNIMPLEMENTED,
    ErrorKind.INTERNAL: grpc.StatusCode.INTERNAL,
}

GRPC_CODE_METADATA_KEY = ERROR_CODE_METADATA_KEY
"""Trailing-metadata key carrying the stable error code on gRPC (the contract's, shared with the client)."""

INTERNAL_MESSAGE = "internal error; the server log has the details"


class ServiceError(Exception):
    """A failure answered to the client: kind (table row), code (stable), message (what was wrong)."""

    def __init__(self, kind: ErrorKind, code: str, message: str, retry_after_s: int | None = None,
                 http_status: int | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.code = code
        self.message = message
        self.retry_after_s = retry_after_s
        self._http_status = http_status

    @property
    def http_status(self) -> int:
        return self._http_status or HTTP_STATUS[self.kind]

    @property
    def grpc_status(self) -> grpc.StatusCode:
        return GRPC_STATUS[self.kind]

    def body(self) -> dict[str, dict[str, str]]:
        """The JSON error body of every transport: {"error": {"code", "message"}}."""
        return {"error": {"code": self.code, "message": self.message}}

    def __repr__(self) -> str:
        return f"ServiceError({self.kind.value}, {self.code!r}, {self.message!r})"


def invalid(code: str, message: str) -> ServiceError:
    """A 400 / INVALID_ARGUMENT error."""
    return ServiceError(ErrorKind.INVALID_INPUT, code, message)


def internal(code: str = "internal", message: str = INTERNAL_MESSAGE) -> ServiceError:
    """A 500 / INTERNAL error; the message must not reveal internals."""
    return ServiceError(ErrorKind.INTERNAL, code, message)
