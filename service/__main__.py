"""python -m service: serve policy bundles over HTTP and gRPC (see `python -m service -h`)."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import sys
from collections.abc import Callable

import uvloop

from ragdp.errors import ConfigError, cli

from . import supervisor
from .config import Settings, load_settings
from .registry import Loader, check_bundles
from .server import Server

log = logging.getLogger("service")


async def serve(settings: Settings, http_socket: socket.socket | None = None,
                loader: Loader | None = None, on_ready: Callable[[], object] | None = None) -> int:
    """Serve until SIGTERM / SIGINT; the exit status. A supervisor (service/supervisor.py)
    passes its HTTP socket, its loader and a callback for the first time it is ready."""
    server = Server(settings, loader, http_socket=http_socket)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    # a supervised serving process starts with them blocked, until they have a handler
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
    if on_ready is not None:
        told = []

        def ready(is_ready: bool) -> None:
            if is_ready and not told:
                told.append(True)
                on_ready()
        server.service.on_ready_change(ready)
    await server.start()
    loaded = asyncio.ensure_future(server.loaded())
    stopped = asyncio.ensure_future(stop.wait())
    await asyncio.wait([loaded, stopped], return_when=asyncio.FIRST_COMPLETED)
    code = 0
    if loaded.done() and loaded.result() == "failed":
        log.error("exiting: %s", server.service.error)
        # a corrupted or edited bundle (a file off its digest) is a configuration error, as a
        # missing one is: exit 2; anything else that fails to load: 1
        code = 2 if isinstance(server.service.failure, ConfigError) else 1
    else:
        await stopped
        log.info("stopping")
    stopped.cancel()
    await server.stop()
    if server.service.building:
        # an engine still compiling in native code would abort the interpreter's exit
        # ("terminate called without an active exception"): leave without it
        log.info("exiting with an engine still being built")
        logging.shutdown()
        os._exit(code)
    return code


@cli("python -m service", needs=("serve",))
def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 stopped by SIGTERM/SIGINT after answering every request; 1 a bundle
    failed to load; 2 bad settings or a missing, corrupted or edited bundle; 130 interrupted
    before serving. Supervised (RAGDP_SUPERVISE, the default), the same: the serving process's
    status."""
    settings = load_settings(argv)
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    check_bundles(settings.bundle_refs)
    if settings.supervise and supervisor.supported():
        return supervisor.supervise(settings, serve)
    return uvloop.run(serve(settings))      # grpc.aio and uvicorn on uvloop


if __name__ == "__main__":
    sys.exit(main())

