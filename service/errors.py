"""The server's one error type. Its `Code` (ragdp_wire/contract.py) carries the HTTP status, the
gRPC status and whether a client may retry, so both transports answer a failure the same way."""

from __future__ import annotations

from ragdp_wire.contract import Code

__all__ = ["Code", "ServiceError", "bounded", "invalid"]

MAX_DETAIL = 2000          # characters of an error's message: a client's text is echoed cut


def bounded(text: str, limit: int = MAX_DETAIL) -> str:
    """`text` cut to `limit` characters (an error never echoes a client's megabyte back)."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text) - limit} more characters)"


class ServiceError(Exception):
    def __init__(self, code: Code, message: str):
        message = bounded(message)
        super().__init__(message)
        self.code, self.message = code, message


def invalid(message: str) -> ServiceError:
    return ServiceError(Code.INVALID_ARGUMENT, message)
