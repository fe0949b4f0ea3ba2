"""The server's one error type. Its `Code` (ragdp_wire/contract.py) carries the HTTP status, the
gRPC status and whether a client may retry, so both transports answer a failure the same way."""

from __future__ import annotations

import logging
import time

from ragdp_wire.contract import Code

__all__ = ["Code", "RateLimitedLog", "ServiceError", "bounded", "invalid"]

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


class RateLimitedLog:
    """At most one warning per `every_s` seconds to `logger`; the next one says how many were
    left out (a client that sends garbage in a loop cannot fill the log)."""

    def __init__(self, logger: logging.Logger, every_s: float = 10.0):
        self.logger, self.every_s = logger, every_s
        self._last = -float("inf")
        self._left_out = 0

    def warning(self, msg: str, *args: object) -> bool:
        """Log `msg % args` unless one was logged less than `every_s` ago; True if logged."""
        now = time.monotonic()
        if now - self._last < self.every_s:
            self._left_out += 1
            return False
        if self._left_out:
            msg += f" (and {self._left_out} more like it in the last {now - self._last:.0f} s)"
        self._last, self._left_out = now, 0
        self.logger.warning(msg, *args)
        return True
