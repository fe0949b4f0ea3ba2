"""The two ways to reach a ragdp server, behind one interface: `HttpTransport` (httpx) and
`GrpcTransport` (grpcio), each with `act(ActRequest) -> ActResponse` and `policies()`.

`https://` and `grpcs://` use TLS: the server's certificate is checked against `ca_file` (default
RAGDP_CA_FILE, else the system's trusted CAs), and `client_cert` / `client_key` (default
RAGDP_CLIENT_CERT / RAGDP_CLIENT_KEY) are presented when the server asks for one (mutual TLS). A
certificate that does not verify is refused at once (`RequestRejected`), never retried.

Every call has a timeout. Failures are sorted by the server's error code (ragdp_wire/contract.py
`Code`): a retryable one (queue full, not ready, shutting down, deadline passed in the queue)
and a connection failure or timeout are retried with jittered exponential back-off until the
retry budget, counted in seconds, is spent (long enough to outlast a server restart); any other
answer, INTERNAL included, raises `RequestRejected` at once: sending it again cannot help.
"""

from __future__ import annotations

import json
import os
import random
import ssl
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar
from urllib.parse import urlparse

from ragdp_wire.contract import (
    ERROR_CODE_KEY,
    REQUEST_ID_KEY,
    ActRequest,
    ActResponse,
    AddDemonstrations,
    Code,
    KnowledgeBaseUpdate,
    PolicyInfo,
    PolicyList,
)
from ragdp_wire.wire import from_json, from_message, to_json, to_message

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


_TLS_WORDS = "CERTIFICATE_VERIFY_FAILED"    # in a gRPC status whose handshake was refused


class _Transient(RemoteError):
    """Internal: a failure worth retrying."""


@dataclass(frozen=True)
class RetryPolicy:
    """How long a call keeps retrying transient failures, and how it paces the retries.

    The default budget, 20 s, is more than twice what a server restart takes: docs/serving.md
    ("Restarts") measured kill -9 of the serving process -> ready in 0.40-0.61 s under load
    (first answer within 0.83 s; the supervisor forks a new one), and issue 26's bound for any
    kill -9 -> ready is 5 s. A cold start (the supervisor itself killed, the orchestrator
    starting a new server) took up to 12.4 s to ready (13.2 s to a first answer) on that
    loaded 2-core VM: the budget outlasts it, but by 1.5x, not 2x; give a larger `budget_s`
    where cold starts on a loaded machine must be ridden out."""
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


@dataclass(frozen=True)
class Tls:
    """What a TLS client trusts and presents (PEM files). Unset fields take RAGDP_CA_FILE,
    RAGDP_CLIENT_CERT and RAGDP_CLIENT_KEY; no CA file: the system's trusted CAs."""
    ca_file: str | None = None
    client_cert: str | None = None
    client_key: str | None = None

    def resolved(self) -> Tls:
        env = os.environ.get
        return Tls(self.ca_file or env("RAGDP_CA_FILE") or None,
                   self.client_cert or env("RAGDP_CLIENT_CERT") or None,
                   self.client_key or env("RAGDP_CLIENT_KEY") or None)

    def context(self) -> ssl.SSLContext:
        t = self.resolved()
        ctx = ssl.create_default_context(cafile=t.ca_file)
        if t.client_cert:
            ctx.load_cert_chain(t.client_cert, t.client_key)
        return ctx

    def grpc_credentials(self):
        import grpc
        t = self.resolved()

        def read(path: str | None) -> bytes | None:
            if path is None:
                return None
            with open(path, "rb") as f:
                return f.read()
        return grpc.ssl_channel_credentials(read(t.ca_file), read(t.client_key),
                                            read(t.client_cert))


def _tls_failure(e: BaseException) -> ssl.SSLError | None:
    """The TLS error under a connection failure, if that is what it was."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, ssl.SSLError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


class HttpTransport:
    def __init__(self, url: str, api_key: str | None = None, timeout_s: float = 30.0,
                 retry: RetryPolicy = RetryPolicy(), tls: Tls = Tls()):
        import httpx
        self._httpx = httpx
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        verify = tls.context() if url.startswith("https://") else True
        self.client = httpx.Client(base_url=url.rstrip("/"), timeout=timeout_s, headers=headers,
                                   verify=verify)
        self.url, self.retry = url, retry

    def _call(self, method: str, path: str, **kw) -> dict:
        httpx = self._httpx

        def once() -> dict:
            try:
                r = self.client.request(method, path, **kw)
            except (httpx.TransportError, httpx.TimeoutException) as e:
                bad = _tls_failure(e)
                if bad is not None:          # a wrong certificate does not fix itself
                    raise RequestRejected(f"TLS: {bad}") from None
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

    def add_demonstrations(self, request: AddDemonstrations, admin_key: str,
                           timeout_s: float | None = None) -> KnowledgeBaseUpdate:
        """The admin call (`POST /v1/admin/knowledge-base`, HTTP only): the demonstrations
        join the knowledge base of the served bundle `request.policy` names, over this
        transport's connection and TLS settings. `admin_key`: the server's RAGDP_ADMIN_KEY
        (sent instead of the API key); `timeout_s`: this call's (an add takes longer than an
        act). Retried like every call: a retry of an add the server had made is refused
        (conflict: its names are taken), never added twice."""
        body = json.dumps(to_json(request, drop_unset=True)).encode()
        kw = {} if timeout_s is None else {"timeout": timeout_s}
        reply = self._call("POST", "/v1/admin/knowledge-base", content=body,
                           headers={"content-type": "application/json",
                                    "Authorization": f"Bearer {admin_key}"}, **kw)
        return from_json(reply, KnowledgeBaseUpdate)

    def close(self) -> None:
        self.client.close()


class GrpcTransport:
    def __init__(self, target: str, api_key: str | None = None, timeout_s: float = 30.0,
                 retry: RetryPolicy = RetryPolicy(), tls: Tls | None = None):
        """`tls`: a TLS channel (grpcs://) trusting and presenting what it says; None: plain."""
        import grpc

        from ragdp_wire.v1 import policy_pb2, policy_pb2_grpc
        self._grpc, self._pb = grpc, policy_pb2
        self.channel = grpc.insecure_channel(target) if tls is None else \
            grpc.secure_channel(target, tls.grpc_credentials())
        self.stub = policy_pb2_grpc.PolicyServiceStub(self.channel)
        self.metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        scheme = "grpc" if tls is None else "grpcs"
        self.url, self.timeout_s, self.retry = f"{scheme}://{target}", timeout_s, retry

    def _call(self, method, request):
        grpc = self._grpc

        def once():
            try:
                return method(request, timeout=self.timeout_s, metadata=self.metadata)
            except grpc.RpcError as e:
                md = dict(e.trailing_metadata() or ())
                code = Code.from_label(md.get(ERROR_CODE_KEY))
                status = e.code()
                details = e.details() or ""
                if code is None and _TLS_WORDS in details:   # a certificate that does not verify
                    raise RequestRejected(f"gRPC {status.name}: TLS: {details}") from None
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
            retry: RetryPolicy = RetryPolicy(), tls: Tls = Tls()) -> Transport:
    """`http://HOST:PORT`, `https://HOST:PORT`, `grpc://HOST:PORT` or `grpcs://HOST:PORT`
    (TLS as `tls` says, by default from RAGDP_CA_FILE, RAGDP_CLIENT_CERT, RAGDP_CLIENT_KEY)."""
    u = urlparse(server)
    if u.scheme in ("http", "https"):
        return HttpTransport(server, api_key, timeout_s, retry, tls)
    if u.scheme in ("grpc", "grpcs"):
        return GrpcTransport(u.netloc, api_key, timeout_s, retry,
                             tls if u.scheme == "grpcs" else None)
    raise ValueError(f"server must be http(s)://HOST:PORT or grpc(s)://HOST:PORT, got "
                     f"{server!r}")
