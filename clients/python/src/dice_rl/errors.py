"""Exceptions raised for gRPC errors of the dice service.

Each maps one gRPC status code and also derives from the builtin exception a Python caller
would expect: a refused argument is a `ValueError`, an unknown agent a `LookupError`, an
unreachable server a `ConnectionError`, a passed deadline a `TimeoutError`, a missing or
insufficient token a `PermissionError`. Every one pickles (an `AsyncVectorEnv` worker sends
its exception to the parent process).
"""

from __future__ import annotations

import grpc

__all__ = [
    "AlreadyExistsError",
    "DeadlineExceededError",
    "DiceError",
    "FailedPreconditionError",
    "InvalidArgumentError",
    "NotFoundError",
    "PermissionDeniedError",
    "ResourceExhaustedError",
    "UnauthenticatedError",
    "UnavailableError",
    "from_code",
    "from_rpc_error",
]


class DiceError(Exception):
    """A call to a dice service failed.

    Args:
        code: The gRPC status code.
        message: The server's message (field, expected and actual value for bad input).
        request_id: The request id of the failed message, when known (`ActStream`).
    """

    def __init__(self, code: grpc.StatusCode, message: str, request_id: str = "") -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.request_id = request_id

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"

    def __reduce__(self) -> tuple[type[DiceError], tuple[grpc.StatusCode, str, str]]:
        return type(self), (self.code, self.message, self.request_id)


class InvalidArgumentError(DiceError, ValueError):
    """The server refused a malformed request (INVALID_ARGUMENT); nothing was stored."""


class NotFoundError(DiceError, LookupError):
    """The agent or checkpoint does not exist (NOT_FOUND)."""


class AlreadyExistsError(DiceError, ValueError):
    """What a create would make exists already, e.g. an agent id in use (ALREADY_EXISTS)."""


class FailedPreconditionError(DiceError, RuntimeError):
    """The agent is not in a state to serve the call (FAILED_PRECONDITION)."""


class ResourceExhaustedError(DiceError, RuntimeError):
    """A limit was exceeded, e.g. the message size (RESOURCE_EXHAUSTED)."""


class UnavailableError(DiceError, ConnectionError):
    """The server cannot be reached or is shutting down (UNAVAILABLE)."""


class DeadlineExceededError(DiceError, TimeoutError):
    """The call's deadline passed before the server answered (DEADLINE_EXCEEDED)."""


class UnauthenticatedError(DiceError, PermissionError):
    """No valid bearer token was sent (UNAUTHENTICATED)."""


class PermissionDeniedError(DiceError, PermissionError):
    """The token's role may not make this call (PERMISSION_DENIED)."""


_BY_CODE: dict[grpc.StatusCode, type[DiceError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgumentError,
    grpc.StatusCode.NOT_FOUND: NotFoundError,
    grpc.StatusCode.ALREADY_EXISTS: AlreadyExistsError,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPreconditionError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
    grpc.StatusCode.UNAVAILABLE: UnavailableError,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceededError,
    grpc.StatusCode.UNAUTHENTICATED: UnauthenticatedError,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDeniedError,
}
_CODE_BY_VALUE: dict[int, grpc.StatusCode] = {c.value[0]: c for c in grpc.StatusCode}


def from_code(code: grpc.StatusCode | int, message: str, request_id: str = "") -> DiceError:
    """The exception for a status code (an `int` as in `ActError.code`, or a StatusCode)."""
    if isinstance(code, int):
        code = _CODE_BY_VALUE.get(code, grpc.StatusCode.UNKNOWN)
    return _BY_CODE.get(code, DiceError)(code, message, request_id)


def from_rpc_error(
    err: grpc.RpcError, address: str | None = None, server: str = "dice serve"
) -> DiceError:
    """The exception for a failed gRPC call.

    With `address`, an unreachable server is named, with the question whether `server`
    runs there.
    """
    code = err.code() if isinstance(err, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = (err.details() if isinstance(err, grpc.Call) else str(err)) or ""
    if code == grpc.StatusCode.UNAVAILABLE and address:
        details = f"cannot reach {address} (is `{server}` running there?): {details}"
    return from_code(code, details)
