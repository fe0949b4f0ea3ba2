"""HTTP connection protection that uvicorn lacks, in its own HTTP/1.1 protocol (httptools):

- a header deadline: a connection must send a request's complete headers within
  `header_timeout_s` (less up to 20 %, drawn per connection: `jittered`) of opening or of its
  last response, else it is closed (idle sockets,
  half-sent headers: slowloris); the body's total deadline is the guard middleware's
  (`service.http.GuardMiddleware`), an idle kept-alive connection is closed by uvicorn's
  keep-alive timeout;
- a header size cap: a request whose request line and headers exceed `max_header_bytes` is
  answered `431 headers_too_large` and the connection closed, whether the headers end or are
  still streaming (httptools itself has no limit: one connection once sent 62 MB of header);
- connection limits that never lock a good client out: at most `max_connections` open and
  `max_per_client` per client address. A new connection over either limit closes the one that
  has been *waiting* longest (idle, sending headers or sending a body), of that client first:
  a connection waits only between a response and the next complete request, which takes a
  well-behaved client microseconds and a slow attacker seconds, so the attacker's connections
  go first and /act, /healthz and /readyz keep answering however many sockets it opens. Only
  when every open connection has a complete request in the server is the new one answered
  `503 resource_exhausted` (JSON, like every refusal here);
- bodies are buffered here until complete (or 64 KiB, when the application starts reading,
  under its own deadline: `service.http.GuardMiddleware`): a request's task starts only then,
  so a body sent a byte at a time costs the parser's callbacks and never a task; its deadline
  (`body_timeout_s`, `admin_body_timeout_s` on admin paths) is kept here, and a declared
  Content-Length over the limit is `413` before any body is read;
- malformed HTTP is `400 bad_request` in the contract's JSON, not uvicorn's text/plain;
- with TLS, the handshake is ours (`TlsGate`), not the event loop's: a TCP connection is counted
  by the same limits from the moment it is accepted, waits like any other connection, and must
  finish its handshake within the header deadline. (uvicorn passes its SSL context to
  `create_server`, where a protocol sees a connection only after its handshake: sockets that
  never handshake were held for asyncio's 60 s outside every limit, and ~650 connects/s took
  the process to its open-file limit.)
"""

from __future__ import annotations

import asyncio
import random
import ssl
from collections import Counter
from collections.abc import Callable

import httptools
from uvicorn.protocols.http.flow_control import HIGH_WATER_LIMIT
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from ragdp_wire.contract import Code

from .front import error_body, error_headers, new_request_id

# an answer written by the protocol itself (no request cycle): status line, headers, JSON
_REASONS = {400: "Bad Request", 408: "Request Timeout", 413: "Content Too Large",
            431: "Request Header Fields Too Large", 503: "Service Unavailable"}
MAX_LIMBO = 64          # refused connections kept until their headers come (to answer 503)
ADMIN_PREFIX = b"/v1/admin/"


def raw_error(code: Code, detail: str) -> bytes:
    """A complete HTTP/1.1 error response in the contract's form, closing the connection."""
    rid = new_request_id()
    body = error_body(code, detail, rid)
    status = code.http_status
    headers = error_headers(code, rid, {"content-type": "application/json",
                                        "connection": "close"})
    return (f"HTTP/1.1 {status} {_REASONS.get(status, '')}\r\n".encode()
            + "".join(f"{k}: {v}\r\n" for k, v in headers.items()).encode()
            + f"content-length: {len(body)}\r\n\r\n".encode() + body)


class ConnectionGuard:
    """The open connections of one HTTP server, shared by its protocol instances (used on the
    event loop only). `waiting` is ordered by when each connection started waiting."""

    def __init__(self, max_connections: int = 8192, max_per_client: int = 128,
                 header_timeout_s: float = 10.0, max_header_bytes: int = 16384,
                 body_timeout_s: float = 10.0, max_body_bytes: int = 1 << 20,
                 admin_body_timeout_s: float = 120.0, max_admin_body_bytes: int = 64 << 20,
                 on_event: Callable[[str], None] | None = None,
                 client_cert_required: bool = False,
                 pace: Callable[[Code, str | None], float] | None = None):
        self.max_connections, self.max_per_client = max_connections, max_per_client
        self.client_cert_required = client_cert_required
        # seconds to wait before refusing a client (service.front.RefusalPacer.delay)
        self.pace = pace or (lambda code, client: 0.0)
        self.header_timeout_s, self.max_header_bytes = header_timeout_s, max_header_bytes
        self.body_limits = {False: (body_timeout_s, max_body_bytes),
                            True: (admin_body_timeout_s, max_admin_body_bytes)}
        self.on_event = on_event or (lambda event: None)
        self.open: set[GuardedProtocol] = set()
        self.waiting: dict[GuardedProtocol, None] = {}
        self.per_client: Counter[str] = Counter()
        self.limbo = 0

    def event(self, name: str) -> None:
        self.on_event(name)

    def admit(self, conn: GuardedProtocol) -> bool:
        """Make room for `conn` (closing the longest-waiting connection where a limit is
        reached); False when no connection can give way."""
        host = conn.host
        if self.per_client[host] >= self.max_per_client:
            victim = next((c for c in self.waiting if c.host == host), None)
            if victim is None:
                return False
            self.evict(victim)
        if len(self.open) >= self.max_connections:
            victim = next(iter(self.waiting), None)
            if victim is None:
                return False
            self.evict(victim)
        self.open.add(conn)
        self.per_client[host] += 1
        self.wait(conn)
        return True

    def evict(self, conn: GuardedProtocol) -> None:
        self.forget(conn)
        conn.transport.abort()
        self.event("evicted")

    def wait(self, conn: GuardedProtocol) -> None:
        """`conn` waits for its next request (or for the rest of this one)."""
        if conn in self.open:
            self.waiting.pop(conn, None)
            self.waiting[conn] = None

    def busy(self, conn: GuardedProtocol) -> None:
        """`conn`'s request is complete: it is the server's turn."""
        self.waiting.pop(conn, None)

    def forget(self, conn: GuardedProtocol) -> None:
        if conn in self.open:
            self.open.discard(conn)
            self.waiting.pop(conn, None)
            self.per_client[conn.host] -= 1
            if self.per_client[conn.host] <= 0:
                del self.per_client[conn.host]


class _HeadersTooLarge(Exception):
    pass


class GuardedProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol under a ConnectionGuard (`guard`, set per server by
    `protocol_class`)."""

    guard: ConnectionGuard

    def connection_made(self, transport: asyncio.Transport) -> None:
        super().connection_made(transport)
        self.host = self.client[0] if self.client else ""
        self._header_bytes, self._in_headers, self._refused, self._tail = 0, True, False, b""
        self._in_message = self._refusing = False
        self._header_timer = self._deferred = self._body_timer = None
        # mutual TLS: the handshake lets a client without a certificate through (CERT_OPTIONAL),
        # so that its request gets a 401 it can read, not a closed socket it would retry
        self._no_client_cert = self.guard.client_cert_required and not \
            transport.get_extra_info("peercert")
        if not self.guard.admit(self):
            self._refused = True
            self.guard.event("refused")
            if self.guard.limbo >= MAX_LIMBO:
                transport.abort()
                return
            self.guard.limbo += 1
        self._arm_header_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
        if self._body_timer is not None:
            self._body_timer.cancel()
        self._deferred = None
        if self._refused:
            self._refused = False
            self.guard.limbo -= 1
        self.guard.forget(self)
        super().connection_lost(exc)

    # -- the header deadline ------------------------------------------------------------------
    def _arm_header_deadline(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
        self._header_timer = self.loop.call_later(
            jittered(self.guard.header_timeout_s), self._header_deadline_passed, self.cycle)

    def _header_deadline_passed(self, armed_for) -> None:
        if self.cycle is armed_for and not self.transport.is_closing():
            self.guard.event("header_timeout")
            self.guard.forget(self)
            self.transport.abort()

    # -- parsing ------------------------------------------------------------------------------
    def data_received(self, data: bytes) -> None:
        if self._refusing:                  # answered (or about to be): nothing more is read
            return
        self._unset_keepalive_if_required()
        if self._in_headers:
            room = self.guard.max_header_bytes - self._header_bytes
            if len(data) > room and b"\r\n\r\n" not in self._tail + data[:max(room, 0) + 4]:
                self._headers_too_large()    # no end of headers within the cap: not parsed
                return
            self._header_bytes += len(data)
            self._tail = data[-3:]
        try:
            self.parser.feed_data(data)
        except httptools.HttpParserUpgrade:
            pass        # as uvicorn without websockets: served as plain HTTP (no log line)
        except httptools.HttpParserError as e:
            if isinstance(e.__context__, _HeadersTooLarge):
                self._headers_too_large()
            else:
                self._refuse(Code.BAD_REQUEST, f"malformed HTTP request ({_reason(e)})")
            return
        if self._in_headers and self._header_bytes > self.guard.max_header_bytes:
            self._headers_too_large()          # still streaming headers past the cap

    def _headers_too_large(self) -> None:
        self._refuse(Code.HEADERS_TOO_LARGE, f"request line and headers over the "
                     f"{self.guard.max_header_bytes}-byte limit")

    def _refuse(self, code: Code, detail: str) -> None:
        """Answer in the contract's JSON and close (no request cycle runs): at once, or, for
        a client whose requests keep being refused, after the refusal pacer's wait (reading
        paused, the connection still counted: an attacker that reconnects as fast as it is
        cut waits for its answers like everyone else's refusals)."""
        if self.transport.is_closing() or self._refusing:
            return
        self._refusing = True
        self.guard.event(code.label)
        delay = self.guard.pace(code, self.host)
        if delay <= 0:
            return self._write_refusal(code, detail)
        self.transport.pause_reading()
        self.loop.call_later(delay, self._write_refusal, code, detail)

    def _write_refusal(self, code: Code, detail: str) -> None:
        self.guard.forget(self)
        if not self.transport.is_closing():
            self.transport.write(raw_error(code, detail))
            self.transport.close()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._in_message = True
        if not self._in_headers:            # pipelined: a new message right after the last
            self._in_headers, self._header_bytes, self._tail = True, 0, b""

    def on_headers_complete(self) -> None:
        size = len(self.url) + sum(len(k) + len(v) + 4 for k, v in self.headers)
        if size > self.guard.max_header_bytes:
            raise _HeadersTooLarge()
        self._in_headers = False
        if self._no_client_cert:
            self._refuse(Code.UNAUTHENTICATED, "this server requires a client certificate "
                         "(mutual TLS) signed by its client CA; present one (ragdp_client: "
                         "RAGDP_CLIENT_CERT and RAGDP_CLIENT_KEY)")
            raise _Refused()
        if self._refused:
            self._refuse(Code.RESOURCE_EXHAUSTED, "the server's HTTP connections are all busy "
                         "with requests; retry shortly")
            raise _Refused()
        admin = self.url.startswith(ADMIN_PREFIX)
        self._body_deadline, limit = self.guard.body_limits[admin]
        length = next((v for k, v in self.headers if k == b"content-length"), b"")
        if length.isdigit() and int(length) > limit:
            self._refuse(Code.PAYLOAD_TOO_LARGE, f"request body over the {limit}-byte limit")
            raise _Refused()
        super().on_headers_complete()

    # -- the body, buffered until complete -----------------------------------------------------
    def _start_asgi_task(self, cycle, app) -> None:
        if cycle.more_body and len(cycle.body) < HIGH_WATER_LIMIT:
            self._deferred = (cycle, app)          # started by on_message_complete / on_body
            self._body_timer = self.loop.call_later(
                jittered(self._body_deadline), self._body_deadline_passed, cycle)
            return
        super()._start_asgi_task(cycle, app)

    def _start_deferred(self) -> None:
        if self._body_timer is not None:
            self._body_timer.cancel()
            self._body_timer = None
        cycle, app = self._deferred
        self._deferred = None
        super()._start_asgi_task(cycle, app)

    def _body_deadline_passed(self, cycle) -> None:
        if self._deferred is not None and self._deferred[0] is cycle:
            self._deferred = None
            self._refuse(Code.REQUEST_TIMEOUT, f"request body not received within "
                         f"{self._body_deadline:g} s")

    def on_body(self, body: bytes) -> None:
        super().on_body(body)
        if self._deferred is not None and len(self.cycle.body) >= HIGH_WATER_LIMIT:
            self._start_deferred()         # a large body: the application reads the rest

    def on_message_complete(self) -> None:
        self._in_message = False
        self.guard.busy(self)
        super().on_message_complete()
        if self._deferred is not None:
            self._start_deferred()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            # an early answer (a refusal before the body was read) leaves the rest of the body
            # to come: its bytes are not the next request's headers (on_message_begin counts
            # those), and the header deadline bounds how long it may take
            if not self._in_message:
                self._in_headers, self._header_bytes, self._tail = True, 0, b""
            self.guard.wait(self)
            self._arm_header_deadline()


class _Refused(Exception):
    """Stops the parser after a refusal was written (its error is then ignored)."""


def jittered(deadline_s: float) -> float:
    """A deadline between 80 % and 100 % of `deadline_s`: sockets an attacker opened together
    are not all cut, answered and reopened in the same event-loop turn (that burst cost the
    well-behaved client's p99 more than the attack itself)."""
    return deadline_s * random.uniform(0.8, 1.0)


def _reason(e: Exception) -> str:
    text = str(e) or type(e).__name__
    return text[:120]


TLS_RECORD_HANDSHAKE = 0x16       # the first byte of a TLS client's hello


class TlsGate(asyncio.Protocol):
    """A TLS server connection under the guard: admitted (or refused) when the TCP connection
    is accepted, counted as waiting while it handshakes, cut when its hello and handshake take
    longer than the header deadline. A client that speaks plain HTTP to the TLS port is
    answered `400 bad_request` in plain HTTP ("use https://"), as nginx does, instead of a
    silent close a client would retry. Once the handshake is done the guarded HTTP protocol
    takes over on the TLS transport and admits itself as any connection does. `guard`, `inner`
    (the guarded protocol class) and `context` are set per server by `protocol_class`."""

    guard: ConnectionGuard
    inner: type[GuardedProtocol]
    context: ssl.SSLContext

    def __init__(self, **kwargs):
        self._kwargs = kwargs                  # uvicorn's, for the HTTP protocol
        self.loop = kwargs.get("_loop") or asyncio.get_event_loop()
        self.transport: asyncio.Transport | None = None
        self.host = ""
        self._timer: asyncio.TimerHandle | None = None
        self._started = False                  # the first bytes came: the handshake runs
        self._early: list[bytes] = []          # application data that came with the handshake
        self._lost = False

    def connection_made(self, transport: asyncio.Transport) -> None:
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.host = peer[0] if peer else ""
        if not self.guard.admit(self):
            self.guard.event("refused")        # every open connection has a request in the
            transport.abort()                  # server: nothing to answer before a handshake
            return
        self._deadline = self.loop.time() + jittered(self.guard.header_timeout_s)
        self._timer = self.loop.call_at(self._deadline, self._too_slow)

    def _too_slow(self) -> None:
        if not self._started and not self.transport.is_closing():
            self.guard.event("tls_timeout")
            self.guard.forget(self)
            self.transport.abort()

    def data_received(self, data: bytes) -> None:
        if self._started:                      # from the TLS transport, before `_handshake`
            self._early.append(data)           # resumed: data right behind the handshake
            return
        self._started = True
        if self._timer is not None:
            self._timer.cancel()
        if data[0] != TLS_RECORD_HANDSHAKE:
            self.guard.event("plain_http_on_tls")
            self.guard.forget(self)
            self.transport.write(raw_error(Code.BAD_REQUEST, "this port serves HTTPS: the "
                                           "request was sent in plain HTTP; use https://"))
            self.transport.close()
            return
        self.transport.pause_reading()
        self.loop.create_task(self._handshake(data))

    async def _handshake(self, hello: bytes) -> None:
        # start_tls connects its TLS protocol with call_soon: two turns from now it is
        # connected, and the bytes read so far go in
        self.loop.call_soon(self.loop.call_soon, self._replay, hello)
        timeout = max(0.01, self._deadline - self.loop.time())
        try:
            tls = await self.loop.start_tls(
                self.transport, self, self.context, server_side=True,
                ssl_handshake_timeout=timeout, ssl_shutdown_timeout=self.guard.header_timeout_s)
        except Exception:  # noqa: BLE001 - every failure closes this one connection
            if self in self.guard.open:        # (an evicted one was counted as such)
                self.guard.event("tls_timeout" if self.loop.time() >= self._deadline - 0.05
                                 else "tls_failed")
            self.guard.forget(self)
            self.transport.abort()
            return
        self.guard.forget(self)
        if self._lost:
            return
        protocol = self.inner(**self._kwargs)
        tls.set_protocol(protocol)
        protocol.connection_made(tls)
        for data in self._early:
            protocol.data_received(data)
        self._early = []

    def _replay(self, data: bytes) -> None:
        """Hand the client's first bytes, read before the handshake started, to the TLS
        protocol (both loops' are buffered protocols)."""
        if self.transport.is_closing():
            return
        tls = self.transport.get_protocol()
        view = memoryview(data)
        while view:
            buf = tls.get_buffer(len(view))
            n = min(len(buf), len(view))
            buf[:n] = view[:n]
            tls.buffer_updated(n)
            view = view[n:]

    def eof_received(self) -> bool:
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self._lost = True
        if self._timer is not None:
            self._timer.cancel()
        self.guard.forget(self)


def protocol_class(guard: ConnectionGuard,
                   tls: ssl.SSLContext | None = None) -> type[asyncio.Protocol]:
    """uvicorn's HTTP/1.1 protocol under `guard` (one class per server); with a TLS context,
    the gate that does the handshake under the guard first (`TlsGate`)."""
    inner = type("GuardedHttpToolsProtocol", (GuardedProtocol,), {"guard": guard})
    if tls is None:
        return inner
    return type("GuardedTlsGate", (TlsGate,), {"guard": guard, "inner": inner, "context": tls})
