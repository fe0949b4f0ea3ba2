"""What every front end of the server does alike: the HTTP app (service.http) and its connection
guard (service.connections), the gRPC servicer (service.grpc_server, also the Ray deployment's
gRPC front) and Ray Serve's HTTP proxy middleware (service.ray.proxy).

- request ids: the client's `x-request-id` (header or metadata) when well formed, else a new
  one;
- the API key a request presents (`Authorization: Bearer <key>` or the key's own header),
  compared in constant time, and who is asking for the session store: the authenticated key
  (never the header's text: `Bearer K` and `x-api-key K` are one caller) at the client's address;
- a refusal's body and headers: `{"detail", "code", "request_id"}` JSON, `X-Request-Id`, and
  `Retry-After` on the codes a client may retry (not DEADLINE_EXCEEDED: its deadline is gone).

It imports only the contract: the Ray proxy loads it in a process without torch or FastAPI.
"""

from __future__ import annotations

import hmac
import json
import re
import secrets
import time
from collections import OrderedDict
from collections.abc import Iterable, Mapping

from ragdp_wire.contract import ERROR_CODE_KEY, REQUEST_ID_KEY, Code

from .errors import bounded

__all__ = ["ERROR_CODE_KEY", "FAULTS", "REQUEST_ID_KEY", "RETRY_AFTER_S", "RefusalPacer",
           "caller", "error_body", "error_headers", "key_matches", "lower_keys", "missing_key",
           "new_request_id", "presented_key", "request_id_from", "retry_after"]

RETRY_AFTER_S = 1
_ID_OK = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")


def new_request_id() -> str:
    return secrets.token_hex(8)


def request_id_from(given: object) -> str:
    """The client's id (1-64 of A-Z a-z 0-9 . _ : -) when it sent a valid one, else a new one."""
    return given if isinstance(given, str) and _ID_OK.match(given) else new_request_id()


def lower_keys(pairs: Iterable[tuple[str, object]] | None) -> dict[str, object]:
    """gRPC metadata (or decoded headers) as a dict with lower-case keys."""
    return {k.lower(): v for k, v in (pairs or ())}


def presented_key(authorization: object, key_header: object) -> str | None:
    """The key a request presents: `Authorization: Bearer <key>`, else the key's own header
    (`x-api-key`, `x-admin-key`)."""
    if isinstance(authorization, str) and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    return key_header if isinstance(key_header, str) else None


def key_matches(expected: str, authorization: object, key_header: object) -> bool:
    """Whether the request presents `expected` (compared in constant time)."""
    given = presented_key(authorization, key_header)
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


def missing_key(metadata: bool = False) -> str:
    """The refusal's detail for a missing or wrong API key (`metadata`: gRPC's wording)."""
    if metadata:
        return ("missing or wrong API key: send metadata 'authorization: Bearer <key>' or "
                "'x-api-key: <key>'")
    return "missing or wrong API key: send 'Authorization: Bearer <key>' or 'x-api-key: <key>'"


def caller(authenticated: bool, host: str | None) -> str:
    """Who is asking, for the session store: the authenticated key (the server has one key:
    its holder) at the client's address."""
    return f"{'key' if authenticated else ''}@{host or ''}"


def retry_after(code: Code) -> str | None:
    """The Retry-After of a refusal: seconds for the codes a client may retry, else None."""
    if code.retryable and code != Code.DEADLINE_EXCEEDED:
        return str(RETRY_AFTER_S)
    return None


def error_body(code: Code, detail: str, rid: str | None) -> bytes:
    """The contract's error body (the detail cut to errors.MAX_DETAIL characters)."""
    return json.dumps({"detail": bounded(detail), "code": code.label, "request_id": rid},
                      separators=(",", ":")).encode()


def error_headers(code: Code, rid: str | None,
                  extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """A refusal's headers but Content-Type and Content-Length: `extra`, then Retry-After and
    X-Request-Id."""
    headers = dict(extra or {})
    after = retry_after(code)
    if after is not None:
        headers["Retry-After"] = after
    if rid:
        headers["X-Request-Id"] = rid
    return headers


FAULTS = frozenset({Code.MALFORMED_JSON, Code.BAD_REQUEST, Code.UNAUTHENTICATED,
                    Code.PERMISSION_DENIED, Code.NOT_FOUND, Code.METHOD_NOT_ALLOWED,
                    Code.PAYLOAD_TOO_LARGE, Code.HEADERS_TOO_LARGE, Code.INVALID_ARGUMENT})
"""Refusals for the client's own fault: what `RefusalPacer` paces (never the server's state:
busy, not ready, a deadline, an internal error)."""


class RefusalPacer:
    """Paces the refusals of a client address whose requests keep being refused for its own
    fault (FAULTS): a token bucket per address, `burst` refusals at once, then `rate` per
    second; past that a refusal is answered after the wait its bucket needs to refill (up to
    `max_delay_s`). A closed-loop attacker sending bad requests as fast as the server refuses
    them then gets ~`rate` refusals a second per connection instead of hundreds, and leaves the
    event loop to the robots; a client that sends a bad request now and then never waits, and
    nothing that succeeds is ever delayed. At most `clients` addresses are remembered (the
    least recently refused forgotten)."""

    def __init__(self, rate: float = 20.0, burst: int = 100, max_delay_s: float = 1.0,
                 clients: int = 4096):
        self.rate, self.burst, self.max_delay_s, self.clients = rate, burst, max_delay_s, clients
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()   # tokens, when

    def delay(self, code: Code, client: str | None, now: float | None = None) -> float:
        """Seconds to wait before answering a refusal with `code` to `client` (0: at once)."""
        if code not in FAULTS:
            return 0.0
        now = time.monotonic() if now is None else now
        key = client or ""
        tokens, then = self._buckets.pop(key, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - then) * self.rate) - 1.0
        # a debt of more than max_delay_s is not kept: waiting longer would only hold sockets
        tokens = max(tokens, -self.max_delay_s * self.rate)
        self._buckets[key] = (tokens, now)
        if len(self._buckets) > self.clients:
            self._buckets.popitem(last=False)
        return 0.0 if tokens >= 0 else min(self.max_delay_s, -tokens / self.rate)
