"""Both transports in one asyncio event loop over one PolicyService.

`Server` opens the ports first (so /healthz answers and /readyz says 503 while loading), then
loads and warms up the policies in a thread. `BackgroundServer` runs one in a thread of its
own, for tests, benchmarks and notebooks."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import resource
import socket
import ssl
import threading
import time

import grpc
import uvicorn
import uvloop

from .config import Settings
from .connections import ConnectionGuard, protocol_class
from .grpc_server import start_grpc
from .http import create_app
from .registry import Loader
from .service import PolicyService

log = logging.getLogger("service.server")


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: the process's owner decides when to stop."""

    @contextlib.contextmanager
    def capture_signals(self):
        yield


def bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY on accepted connections only for
    # sockets that say they are TCP; without it keep-alive responses stall ~40 ms (Nagle +
    # delayed ACK)
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


FILES_SPARE = 256            # open files kept for everything but HTTP connections


def connection_limit(wanted: int) -> int:
    """`wanted` HTTP connections, or as many as the open-file limit allows (raised towards its
    hard limit first: each connection is a file, and the usual soft limit of 1024 would make
    accept() fail before the guard could make room)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    needed = wanted + FILES_SPARE
    if soft != resource.RLIM_INFINITY and soft < needed:
        target = needed if hard == resource.RLIM_INFINITY else min(hard, needed)
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    if soft != resource.RLIM_INFINITY and soft < needed:
        limit = max(16, soft - FILES_SPARE)
        log.warning("open-file limit %d: at most %d HTTP connections (RAGDP_MAX_CONNECTIONS "
                    "is %d)", soft, limit, wanted)
        return limit
    return wanted


def tls_context(s: Settings) -> ssl.SSLContext | None:
    """The HTTP server's TLS context (None without a certificate). With a client CA, a client
    certificate is verified when one is presented and a request without one is refused by the
    connection guard with 401 (CERT_OPTIONAL: a handshake that failed for want of a
    certificate would only close the socket, which a client cannot tell from a restart). The
    handshake runs in the guard's protocol (service.connections.TlsGate), not in uvicorn's, so
    that its sockets are counted and its deadline kept."""
    if not s.tls:
        return None
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(str(s.tls_cert_file), str(s.tls_key_file))
    if s.tls_client_ca_file is not None:
        ctx.verify_mode = ssl.CERT_OPTIONAL
        ctx.load_verify_locations(str(s.tls_client_ca_file))
    return ctx


class Server:
    """`http_socket`: a listening socket to serve HTTP on (a supervisor's, bound once for every
    serving process it forks) instead of binding `settings.http_port`."""

    def __init__(self, settings: Settings, loader: Loader | None = None,
                 http_socket: socket.socket | None = None):
        self.settings = settings
        self._http_socket = http_socket
        self.service = PolicyService(settings, loader)
        self.http_port: int | None = None
        self.grpc_port: int | None = None
        self._grpc: grpc.aio.Server | None = None
        self._uvicorn: _Uvicorn | None = None
        self._tasks: list[asyncio.Task] = []

    async def start(self) -> None:
        s = self.settings
        self._grpc, self.grpc_port = await start_grpc(self.service, s.host, s.grpc_port)
        sock = self._http_socket or bind(s.host, s.http_port)
        self.http_port = sock.getsockname()[1]
        metrics = self.service.metrics
        self.guard = ConnectionGuard(
            connection_limit(s.max_connections), s.max_connections_per_client,
            s.header_timeout_s, s.max_header_bytes, s.body_timeout_s, s.max_body_bytes,
            s.admin_body_timeout_s, s.max_admin_body_bytes,
            on_event=lambda e: metrics.connection_events.labels(e).inc(),
            client_cert_required=s.tls_client_ca_file is not None,
            pace=self.service.pacer.delay)
        metrics.connections.set_function(lambda: len(self.guard.open))
        config = uvicorn.Config(
            create_app(self.service), log_level=s.log_level.lower(), access_log=False,
            lifespan="off", http=protocol_class(self.guard, tls_context(s)), ws="none",
            timeout_keep_alive=max(1, round(s.keep_alive_s)),
            limit_concurrency=None,             # the guard's limits (service/connections.py)
            # every request is answered before the ports close (service.close), so this only
            # bounds how long a stuck connection can hold the exit
            timeout_graceful_shutdown=max(1, int(s.shutdown_grace_s)))
        self._uvicorn = _Uvicorn(config)
        self._tasks.append(asyncio.create_task(self._uvicorn.serve(sockets=[sock])))
        while not self._uvicorn.started:
            if self._tasks[0].done():
                self._tasks[0].result()          # raises what stopped uvicorn
                raise RuntimeError("the HTTP server stopped during start-up")
            await asyncio.sleep(0.01)
        log.info("HTTP on %s:%d, gRPC on %s:%d; loading policies", s.host, self.http_port,
                 s.host, self.grpc_port)
        self._tasks.append(asyncio.create_task(self.service.load()))

    async def loaded(self) -> str:
        """Wait for loading to end; returns the service state ("ready" or "failed")."""
        await self._tasks[1]
        return self.service.state

    async def stop(self) -> None:
        """Graceful: readiness drops, every queued request is answered (computed within the
        grace period, else UNAVAILABLE), then the ports close."""
        end = time.monotonic() + self.settings.shutdown_grace_s     # one grace for it all

        def left() -> float:
            return max(0.0, end - time.monotonic())
        if len(self._tasks) > 1 and not self._tasks[1].done():
            self._tasks[1].cancel()
        await self.service.close(left())
        if self._grpc is not None:
            await self._grpc.stop(left())
        if self._uvicorn is not None:
            self._uvicorn.config.timeout_graceful_shutdown = max(0.1, left())
            self._uvicorn.should_exit = True
            with contextlib.suppress(asyncio.CancelledError):
                await self._tasks[0]


class BackgroundServer:
    """A Server in a thread with its own event loop:

        with BackgroundServer(settings) as srv:
            srv.wait_ready(); httpx.post(f"{srv.http_url}/act", ...)
    """

    def __init__(self, settings: Settings, loader: Loader | None = None):
        self.server = Server(settings, loader)
        self._loop = uvloop.new_event_loop()          # as python -m service runs
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="ragdp-server", daemon=True)

    @property
    def service(self) -> PolicyService:
        return self.server.service

    @property
    def http_url(self) -> str:
        scheme = "https" if self.server.settings.tls else "http"
        return f"{scheme}://{self.server.settings.host}:{self.server.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"{self.server.settings.host}:{self.server.grpc_port}"

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self.server.start())
        except BaseException as e:  # noqa: BLE001 - handed to the starting thread
            self._error = e
            self._started.set()
            return
        self._started.set()
        self._loop.run_forever()

    def start(self, timeout: float = 60) -> BackgroundServer:
        """Start the thread and wait up to `timeout` s for the ports to open."""
        self._thread.start()
        if not self._started.wait(timeout):
            raise TimeoutError(f"the server did not open its ports within {timeout} s")
        if self._error is not None:
            raise self._error
        return self

    def wait_ready(self, timeout: float = 120, engines: bool = True) -> None:
        """Wait until the server is ready and (with `engines`) its engines are built, so that
        what is measured or tested is what a settled server runs."""
        state = asyncio.run_coroutine_threadsafe(self.server.loaded(), self._loop).result(timeout)
        if state != "ready":
            raise RuntimeError(f"server did not become ready: {self.service.error}")
        built = self.service.engines_built
        if engines and built is not None:
            async def wait():
                return await built
            asyncio.run_coroutine_threadsafe(wait(), self._loop).result(timeout)

    def stop(self) -> None:
        if self._thread.is_alive():
            asyncio.run_coroutine_threadsafe(self.server.stop(), self._loop).result(60)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)
            self.service.join_engines(120)

    def __enter__(self) -> BackgroundServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
