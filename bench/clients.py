"""Load generators shared by the serving benches (bench.serving, bench.ray_serving)."""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import socket
import time
from concurrent.futures import ProcessPoolExecutor
from urllib.parse import urlsplit

import grpc
import httpx
import orjson

from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.v1 import policy_pb2_grpc as pb_grpc


def serving(http_url: str, grpc_target: str) -> bool:
    """Whether a server answers /readyz with 200 and gRPC health with SERVING."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    try:
        r = httpx.get(f"{http_url}/readyz", timeout=2)
        if r.status_code != 200 or r.json().get("engines") == "building":
            return False
    except (httpx.TransportError, ValueError):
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


class Connection:
    """One kept-alive HTTP/1.1 connection: POST /act, the JSON answer. The load generators'
    HTTP client: what a robot's own machine spends on a call is not the server's, so the
    clients that share the server's cores here should cost as little as they can (like wrk):
    16 closed-loop httpx clients in 2 processes got 48-66 % of the requests/s these did from
    the same server in the same run (three runs, docs/serving.md)."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader = self.writer = None

    async def act(self, body: bytes) -> dict:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        self.writer.write(b"POST /act HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json"
                          b"\r\nContent-Length: %d\r\n\r\n%s" % (len(body), body))
        head = await self.reader.readuntil(b"\r\n\r\n")
        length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length"))
        payload = await self.reader.readexactly(length)
        status = int(head.split(b" ", 2)[1])
        if status != 200:
            raise RuntimeError(f"HTTP {status}: {payload[:200]!r}")
        return orjson.loads(payload)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


CLIENTS_PER_PROCESS = 8      # one Python process drives more than ~16 httpx clients badly


async def closed_loop(transport: str, http_url: str, grpc_target: str, body: bytes, msg,
                      clients: int, seconds: float, timeout_s: float,
                      processes: int | None = None) -> tuple[list[float], list[int], float]:
    """`clients` closed-loop clients sending one /act body (transport "http": a kept-alive
    raw HTTP/1.1 `Connection` each; "httpx": one pooled httpx AsyncClient per process) or one
    ActRequest message ("grpc": one channel per process) for `seconds`: (latencies ms, batch
    sizes the server reported, wall seconds). The clients are spread over `processes` client
    processes (default one per CLIENTS_PER_PROCESS clients), as robots are: 32 httpx clients
    in one process spend ~1 s of their p99 in their own event loop and pool (measured:
    docs/serving.md), which would be charged to the server."""
    n = processes or -(-clients // CLIENTS_PER_PROCESS)
    if n <= 1:
        return await _closed_loop(transport, http_url, grpc_target, body, msg.SerializeToString(),
                                  clients, None, seconds, timeout_s)
    shares = [clients // n + (i < clients % n) for i in range(n)]
    start = time.perf_counter() + 5.0           # CLOCK_MONOTONIC: the same in every process
    loop = asyncio.get_running_loop()
    ctx = multiprocessing.get_context("spawn")  # the parent may hold torch's threads
    with ProcessPoolExecutor(n, mp_context=ctx) as pool:
        parts = await asyncio.gather(*(loop.run_in_executor(
            pool, _closed_loop_process, transport, http_url, grpc_target, body,
            msg.SerializeToString(), k, start, seconds, timeout_s) for k in shares))
    lat = [x for p in parts for x in p[0]]
    batch = [x for p in parts for x in p[1]]
    return lat, batch, max(p[2] for p in parts)


def _closed_loop_process(transport: str, http_url: str, grpc_target: str, body: bytes,
                         msg: bytes, clients: int, start: float, seconds: float,
                         timeout_s: float) -> tuple[list[float], list[int], float]:
    return asyncio.run(_closed_loop(transport, http_url, grpc_target, body, msg, clients, start,
                                    seconds, timeout_s))


async def _closed_loop(transport: str, http_url: str, grpc_target: str, body: bytes,
                       msg: bytes, clients: int, start: float | None, seconds: float,
                       timeout_s: float) -> tuple[list[float], list[int], float]:
    """One process's clients; from `start` (perf_counter; None: now) for `seconds`: (latencies,
    batch sizes, seconds from start to the last answer)."""
    request = pb.ActRequest.FromString(msg)
    lat: list[float] = []
    batch: list[int] = []
    headers = {"content-type": "application/json"}
    if start is not None:
        await asyncio.sleep(max(0.0, start - time.perf_counter()))
    t0 = time.perf_counter()
    stop = t0 + seconds

    async def http_worker(cl: httpx.AsyncClient):
        while time.perf_counter() < stop:
            t = time.perf_counter()
            r = await cl.post("/act", content=body, headers=headers)
            lat.append((time.perf_counter() - t) * 1e3)
            batch.append(json.loads(r.content)["batch_size"])

    async def grpc_worker(stub):
        while time.perf_counter() < stop:
            t = time.perf_counter()
            r = await stub.Act(request, timeout=timeout_s)
            lat.append((time.perf_counter() - t) * 1e3)
            batch.append(r.batch_size)

    async def raw_worker(conn: Connection):
        try:
            while time.perf_counter() < stop:
                t = time.perf_counter()
                r = await conn.act(body)
                lat.append((time.perf_counter() - t) * 1e3)
                batch.append(r["batch_size"])
        finally:
            conn.close()

    if transport == "http":
        u = urlsplit(http_url)
        await asyncio.gather(*(raw_worker(Connection(u.hostname, u.port or 80))
                               for _ in range(clients)))
    elif transport == "httpx":
        async with httpx.AsyncClient(base_url=http_url, timeout=timeout_s,
                                     limits=httpx.Limits(max_connections=clients)) as cl:
            await asyncio.gather(*(http_worker(cl) for _ in range(clients)))
    else:
        async with grpc.aio.insecure_channel(grpc_target) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            await asyncio.gather(*(grpc_worker(stub) for _ in range(clients)))
    return lat, batch, time.perf_counter() - t0
