"""The transports' floors for bench.serving: a bare FastAPI app on uvicorn (the server's own
uvicorn settings and protocol) whose POST /act reads the body and answers a canned /act
response, and a bare grpc.aio server whose PolicyService/Act answers a canned ActResponse.
Nothing is decoded, validated or computed: what a request costs here is what the transport
alone costs.

    python -m bench.echo --http-port P --grpc-port Q --response RESPONSE.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
from pathlib import Path

import grpc
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import Response

from proto import contract as c
from proto.ragdp.v1 import policy_pb2_grpc as pb_grpc
from proto.wire import from_json, to_message
from service.connections import protocol_class


def http_app(body: bytes) -> FastAPI:
    app = FastAPI()

    @app.post("/act")
    async def act(request: Request) -> Response:
        await request.body()
        return Response(body, media_type="application/json")

    @app.get("/readyz")
    async def ready() -> dict:
        return {"status": "ready"}

    return app


class EchoServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, reply):
        self.reply = reply

    async def Act(self, request, context):
        return self.reply


async def serve(http_port: int, grpc_port: int, response: Path) -> None:
    body = response.read_bytes()
    reply = to_message(from_json(json.loads(body), c.ActResponse))
    server = grpc.aio.server()
    pb_grpc.add_PolicyServiceServicer_to_server(EchoServicer(reply), server)
    server.add_insecure_port(f"127.0.0.1:{grpc_port}")
    await server.start()
    config = uvicorn.Config(http_app(body), host="127.0.0.1", port=http_port, log_level="warning",
                            access_log=False, lifespan="off", http=protocol_class(10.0))
    await uvicorn.Server(config).serve()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--http-port", type=int, required=True)
    ap.add_argument("--grpc-port", type=int, required=True)
    ap.add_argument("--response", type=Path, required=True)
    args = ap.parse_args()
    asyncio.run(serve(args.http_port, args.grpc_port, args.response))


if __name__ == "__main__":
    main()
