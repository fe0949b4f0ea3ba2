"""python -m service: serve policy bundles over HTTP and gRPC (see `python -m service -h`)."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import sys

import uvloop

from ragdp.errors import ConfigError, cli

from .config import Settings, load_settings
from .registry import check_bundles
from .server import Server

log = logging.getLogger("service")


async def serve(settings: Settings) -> int:
    server = Server(settings)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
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


@cli("python -m service")
def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 stopped by SIGTERM/SIGINT after answering every request; 1 a bundle
    failed to load; 2 bad settings or a missing, corrupted or edited bundle."""
    settings = load_settings(argv)
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    check_bundles(settings.bundle_refs)
    return uvloop.run(serve(settings))      # grpc.aio and uvicorn on uvloop


if __name__ == "__main__":
    sys.exit(main())

