"""Exceptions raised for gRPC errors of the dice service.

Each maps one gRPC status code and also derives from the builtin exception a Python caller
would expect: a refused argument is a `ValueError`, an unknown agent a `LookupError`.
"""

from __future__ import annotations

import grpc

__all__ = [
    "DiceError",
    "FailedPreconditionError",
    "InvalidArgumentError",
    "NotFoundError",
    "ResourceExhaustedError",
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


_BY_CODE: dict[grpc.StatusCode, type[DiceError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgumentError,
    grpc.StatusCode.NOT_FOUND: NotFoundError,
    grpc.StatusCode.ALREADY_EXISTS: AlreadyExistsError,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPreconditionError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
}
_CODE_BY_VALUE: dict[int, grpc.StatusCode] = {c.value[0]: c for c in grpc.StatusCode}


def from_code(code: grpc.StatusCode | int, message: str, request_id: str = "") -> DiceError:
    """The exception for a status code (an `int` as in `ActError.code`, or a StatusCode)."""
    if isinstance(code, int):
        code = _CODE_BY_VALUE.get(code, grpc.StatusCode.UNKNOWN)
    return _BY_CODE.get(code, DiceError)(code, message, request_id)


def from_rpc_error(err: grpc.RpcError) -> DiceError:
    """The exception for a failed gRPC call."""
    code = err.code() if isinstance(err, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = err.details() if isinstance(err, grpc.Call) else str(err)
    return from_code(code, details or "")
