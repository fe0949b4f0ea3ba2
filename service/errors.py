"""The server's one error type. Its `Code` (proto/contract.py) carries the HTTP status, the
gRPC status and whether a client may retry, so both transports answer a failure the same way."""

from __future__ import annotations

from proto.contract import Code

__all__ = ["Code", "ServiceError", "invalid"]


class ServiceError(Exception):
    def __init__(self, code: Code, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def invalid(message: str) -> ServiceError:
    return ServiceError(Code.INVALID_ARGUMENT, message)
