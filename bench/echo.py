"""The transports' floors for bench.serving: a bare FastAPI app on uvicorn (the server's own
uvicorn settings and protocol) whose POST /act reads the body and answers a canned /act
response, and a bare grpc.aio server whose PolicyService/Act answers a canned ActResponse.
Nothing is decoded, validated or computed: what a request costs here is what the transport
alone costs.

    python -m bench.echo --http-port P --grpc-port Q --response RESPONSE.json [--hold-ms MS]

`--hold-ms MS` makes it the floor of a server that computes: each request hands MS of busy
work (numpy reductions over a buffer the size of the network's float32 weights, the GIL
released, like a forward pass) to one worker thread and answers when it is done, as the
server's inference thread does. On this VM a request that waits a few ms for a thread costs
~1-2 ms more round trip than one answered at once (the idle client and event loop wake
slower, the caches come back cold), whatever the server does: docs/serving.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np
import uvicorn
import uvloop
from fastapi import FastAPI, Request
from fastapi.responses import Response

from ragdp_wire import contract as c
from ragdp_wire.v1 import policy_pb2_grpc as pb_grpc
from ragdp_wire.wire import from_json, to_message
from service.connections import ConnectionGuard, protocol_class


class Hold:
    """`ms` of busy work in one worker thread per request (none when ms is 0)."""

    def __init__(self, ms: float, buffer_mb: float = 17.0):
        self.s = ms / 1e3
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="echo-hold") if ms > 0 else None
        self.buf = np.ones(int(buffer_mb * 2**20 / 4), np.float32) if ms > 0 else None

    def _work(self) -> None:
        end, i, step = time.perf_counter() + self.s, 0, 1 << 18      # 1 MB slices, in turn
        while time.perf_counter() < end:
            self.buf[i:i + step].sum()
            i = (i + step) % len(self.buf)

    async def __call__(self) -> None:
        if self.pool is not None:
            await asyncio.wrap_future(self.pool.submit(self._work))


def http_app(body: bytes, hold: Hold) -> FastAPI:
    app = FastAPI()

    @app.post("/act")
    async def act(request: Request) -> Response:
        await request.body()
        await hold()
        return Response(body, media_type="application/json")

    @app.get("/readyz")
    async def ready() -> dict:
        return {"status": "ready"}

    return app


class EchoServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, reply, hold: Hold):
        self.reply, self.hold = reply, hold

    async def Act(self, request, context):
        await self.hold()
        return self.reply


async def serve(http_port: int, grpc_port: int, response: Path, hold_ms: float) -> None:
    body = response.read_bytes()
    reply = to_message(from_json(json.loads(body), c.ActResponse))
    hold = Hold(hold_ms)
    server = grpc.aio.server()
    pb_grpc.add_PolicyServiceServicer_to_server(EchoServicer(reply, hold), server)
    server.add_insecure_port(f"127.0.0.1:{grpc_port}")
    await server.start()
    config = uvicorn.Config(http_app(body, hold), host="127.0.0.1", port=http_port,
                            log_level="warning", access_log=False, lifespan="off",
                            http=protocol_class(ConnectionGuard(max_per_client=4096)))
    await uvicorn.Server(config).serve()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--http-port", type=int, required=True)
    ap.add_argument("--grpc-port", type=int, required=True)
    ap.add_argument("--response", type=Path, required=True)
    ap.add_argument("--hold-ms", type=float, default=0.0,
                    help="busy work per request in a worker thread (default 0: answer at once)")
    args = ap.parse_args()
    uvloop.run(serve(args.http_port, args.grpc_port, args.response, args.hold_ms))


if __name__ == "__main__":
    main()
