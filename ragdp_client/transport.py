"""The two ways to reach a ragdp server, behind one interface: `HttpTransport` (httpx) and
`GrpcTransport` (grpcio), each with `act(ActRequest) -> ActResponse` and `policies()`.

Every call has a timeout. Failures are sorted by the server's error code (proto/contract.py
`Code`): a retryable one (queue full, not ready, shutting down, deadline passed in the queue)
and a connection failure or timeout are retried with jittered exponential back-off until the
retry budget, counted in seconds, is spent (long enough to outlast a server restart); any other
answer, INTERNAL included, raises `RequestRejected` at once: sending it again cannot help.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar
from urllib.parse import urlparse

from proto.contract import (
    ERROR_CODE_KEY,
    REQUEST_ID_KEY,
    ActRequest,
    ActResponse,
    Code,
    PolicyInfo,
    PolicyList,
)
from proto.wire import from_json, from_message, to_json, to_message

T = TypeVar("T")


class RemoteError(Exception):
    """A call that failed; `code` is the server's error code when it answered with one."""

    def __init__(self, message: str, code: Code | None = None, request_id: str | None = None):
        super().__init__(message)
        self.code, self.request_id = code, request_id


class RequestRejected(RemoteError):
    """The server answered with a non-retryable error (a bad request, or a failure inside
    the server): sending it again cannot help."""


class ServerUnavailable(RemoteError):
    """The server could not be reached, or kept failing transiently for the whole budget."""


class _Transient(RemoteError):
    """Internal: a failure worth retrying."""


@dataclass(frozen=True)
class RetryPolicy:
    budget_s: float = 20.0         # keep retrying transient failures for this long
    backoff_s: float = 0.1         # first pause; doubled after every failure, with jitter
    max_backoff_s: float = 2.0

    def run(self, fn: Callable[[], T]) -> T:
        start = time.monotonic()
        delay, attempts = self.backoff_s, 0
        while True:
            attempts += 1
            try:
                return fn()
            except _Transient as e:
                pause = min(self.max_backoff_s, delay) * (0.5 + random.random())
                elapsed = time.monotonic() - start
                if elapsed + pause > self.budget_s:
                    raise ServerUnavailable(f"{e} (gave up after {attempts} attempts in "
                                            f"{elapsed:.1f} s)", e.code, e.request_id) from None
                time.sleep(pause)
                delay *= 2


def _classify(message: str, code: Code | None, request_id: str | None,
              transient_without_code: bool) -> RemoteError:
    retry = code.retryable if code is not None else transient_without_code
    return (_Transient if retry else RequestRejected)(message, code, request_id)


class HttpTransport:
    def __init__(self, url: str, api_key: str | None = None, timeout_s: float = 30.0,
                 retry: RetryPolicy = RetryPolicy()):
        import httpx
        self._httpx = httpx
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.client = httpx.Client(base_url=url.rstrip("/"), timeout=timeout_s, headers=headers)
        self.url, self.retry = url, retry

    def _call(self, method: str, path: str, **kw) -> dict:
        httpx = self._httpx

        def once() -> dict:
            try:
                r = self.client.request(method, path, **kw)
            except (httpx.TransportError, httpx.TimeoutException) as e:
                raise _Transient(f"{type(e).__name__}: {e}") from None
            if r.status_code < 400:
                return r.json()
            try:
                body = r.json()
                detail, label = body.get("detail", r.text), body.get("code")
            except ValueError:
                detail, label = r.text[:500], None
            code = Code.from_label(label)
            raise _classify(f"HTTP {r.status_code} {label or ''}: {detail}".replace("  ", " "),
                            code, r.headers.get("x-request-id"),
                            r.status_code in (502, 503, 504))
        return self.retry.run(once)

    def policies(self) -> list[PolicyInfo]:
        return from_json(self._call("GET", "/v1/policies"), PolicyList).policies

    def act(self, request: ActRequest) -> ActResponse:
        body = json.dumps(to_json(request, drop_unset=True)).encode()
        reply = self._call("POST", "/act", content=body,
                           headers={"content-type": "application/json"})
        return from_json(reply, ActResponse)

    def close(self) -> None:
        self.client.close()


class GrpcTransport:
    def __init__(self, target: str, api_key: str | None = None, timeout_s: float = 30.0,
                 retry: RetryPolicy = RetryPolicy()):
        import grpc

        from proto.ragdp.v1 import policy_pb2, policy_pb2_grpc
        self._grpc, self._pb = grpc, policy_pb2
        self.channel = grpc.insecure_channel(target)
        self.stub = policy_pb2_grpc.PolicyServiceStub(self.channel)
        self.metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        self.url, self.timeout_s, self.retry = f"grpc://{target}", timeout_s, retry

    def _call(self, method, request):
        grpc = self._grpc

        def once():
            try:
                return method(request, timeout=self.timeout_s, metadata=self.metadata)
            except grpc.RpcError as e:
                md = dict(e.trailing_metadata() or ())
                code = Code.from_label(md.get(ERROR_CODE_KEY))
                status = e.code()
                # without the server's code: a connection failure or this call's own timeout
                transient = status in (grpc.StatusCode.UNAVAILABLE,
                                       grpc.StatusCode.DEADLINE_EXCEEDED)
                raise _classify(f"gRPC {status.name}: {e.details()}", code,
                                md.get(REQUEST_ID_KEY), transient) from None
        return self.retry.run(once)

    def policies(self) -> list[PolicyInfo]:
        r = self._call(self.stub.ListPolicies, self._pb.ListPoliciesRequest())
        return from_message(r, PolicyList).policies

    def act(self, request: ActRequest) -> ActResponse:
        return from_message(self._call(self.stub.Act, to_message(request)), ActResponse)

    def close(self) -> None:
        self.channel.close()


Transport = HttpTransport | GrpcTransport


def connect(server: str, api_key: str | None = None, timeout_s: float = 30.0,
            retry: RetryPolicy = RetryPolicy()) -> Transport:
    """`http://HOST:PORT` (or https) or `grpc://HOST:PORT`."""
    u = urlparse(server)
    if u.scheme in ("http", "https"):
        return HttpTransport(server, api_key, timeout_s, retry)
    if u.scheme == "grpc":
        return GrpcTransport(u.netloc, api_key, timeout_s, retry)
    raise ValueError(f"server must be http://HOST:PORT or grpc://HOST:PORT, got {server!r}")
