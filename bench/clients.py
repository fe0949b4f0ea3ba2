"""Load generators shared by the serving benches (bench.serving, bench.ray_serving)."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import grpc
import httpx

from proto.ragdp.v1 import policy_pb2_grpc as pb_grpc


def serving(http_url: str, grpc_target: str) -> bool:
    """Whether a server answers /readyz with 200 and gRPC health with SERVING."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    try:
        if httpx.get(f"{http_url}/readyz", timeout=2).status_code != 200:
            return False
    except httpx.TransportError:
        return False
    with grpc.insecure_channel(grpc_target) as ch:
        try:
            r = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=2)
        except grpc.RpcError:
            return False
    return r.status == health_pb2.HealthCheckResponse.SERVING


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def closed_loop(transport: str, http_url: str, grpc_target: str, body: bytes, msg,
                      clients: int, seconds: float, timeout_s: float
                      ) -> tuple[list[float], list[int], float]:
    """`clients` closed-loop clients sending one /act body (HTTP, one pooled httpx client) or
    one ActRequest message (gRPC, one channel) for `seconds`: (latencies ms, batch sizes the
    server reported, wall seconds)."""
    lat: list[float] = []
    batch: list[int] = []
    stop = time.perf_counter() + seconds
    headers = {"content-type": "application/json"}

    async def http_worker(cl: httpx.AsyncClient):
        while time.perf_counter() < stop:
            t = time.perf_counter()
            r = await cl.post("/act", content=body, headers=headers)
            lat.append((time.perf_counter() - t) * 1e3)
            batch.append(json.loads(r.content)["batch_size"])

    async def grpc_worker(stub):
        while time.perf_counter() < stop:
            t = time.perf_counter()
            r = await stub.Act(msg, timeout=timeout_s)
            lat.append((time.perf_counter() - t) * 1e3)
            batch.append(r.batch_size)

    t0 = time.perf_counter()
    if transport == "http":
        async with httpx.AsyncClient(base_url=http_url, timeout=timeout_s,
                                     limits=httpx.Limits(max_connections=clients)) as cl:
            await asyncio.gather(*(http_worker(cl) for _ in range(clients)))
    else:
        async with grpc.aio.insecure_channel(grpc_target) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            await asyncio.gather(*(grpc_worker(stub) for _ in range(clients)))
    return lat, batch, time.perf_counter() - t0
