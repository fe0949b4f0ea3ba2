"""Serving overhead and throughput of the policy server on this machine.

    python -m bench.serving --bundle DIR [--out bench/results/serving.json] [--seconds 3]

- overhead: one request at a time (p50/p99 over --requests calls) of an in-process
  `Policy.act`, of HTTP /act and of gRPC Act for the same request (policy, plan, observation,
  seed), against a server started as a separate process with batching off;
- throughput: requests/s with 1, 4 and 16 concurrent clients (closed loop, --seconds each) over
  HTTP and gRPC, with batching on (max batch 16, max wait 2 ms) and off (max batch 1).
The server runs with 1 torch thread; so does the in-process reference.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import torch

from bench.common import machine, write_json
from proto.ragdp.v1 import policy_pb2 as pb
from proto.ragdp.v1 import policy_pb2_grpc as pb_grpc
from ragdp.bundle import load_bundle

ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(ms: list[float]) -> dict:
    a = np.sort(np.asarray(ms))
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean()), "runs": len(a)}


class ServerProcess:
    def __init__(self, bundle: str, max_batch: int, max_wait_ms: float):
        self.http, self.grpc = _port(), _port()
        env = {**os.environ, "PYTHONPATH": str(ROOT), "RAGDP_LOG_LEVEL": "warning",
               "RAGDP_MAX_BATCH": str(max_batch), "RAGDP_MAX_WAIT_MS": str(max_wait_ms),
               "RAGDP_QUEUE_SIZE": "256", "RAGDP_TORCH_THREADS": "1",
               "RAGDP_HTTP_PORT": str(self.http), "RAGDP_GRPC_PORT": str(self.grpc)}
        self.proc = subprocess.Popen([sys.executable, "-m", "service", "--bundle", bundle],
                                     cwd=ROOT, env=env)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"http://127.0.0.1:{self.http}/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.close()
        raise RuntimeError("server did not become ready")

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def overhead(bundle: str, policy_name: str, req: dict, n: int) -> dict:
    b = load_bundle(bundle)
    policy = b.policies[policy_name.split("-", 1)[1]]
    obs = np.asarray(req["observation"], np.float32)[None]
    plan = policy.plan(req["sampler"], req.get("num_steps"), req.get("leap_ratio"))
    for _ in range(5):
        policy.act(obs, plan, [req["seed"]])
    inproc = []
    for _ in range(n):
        t = time.perf_counter()
        policy.act(obs, plan, [req["seed"]])
        inproc.append((time.perf_counter() - t) * 1e3)
    srv = ServerProcess(bundle, max_batch=1, max_wait_ms=0)
    try:
        http_ms = []
        with httpx.Client(base_url=f"http://127.0.0.1:{srv.http}", timeout=30) as c:
            for i in range(n + 5):
                t = time.perf_counter()
                r = c.post("/act", json=req)
                if i >= 5:
                    http_ms.append((time.perf_counter() - t) * 1e3)
                assert r.status_code == 200, r.text
        grpc_ms = []
        with grpc.insecure_channel(f"127.0.0.1:{srv.grpc}") as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            msg = _grpc_request(req)
            for i in range(n + 5):
                t = time.perf_counter()
                stub.Act(msg, timeout=30)
                if i >= 5:
                    grpc_ms.append((time.perf_counter() - t) * 1e3)
    finally:
        srv.close()
    ip, h, g = _stats(inproc), _stats(http_ms), _stats(grpc_ms)
    return {"in_process": ip, "http": h, "grpc": g,
            "http_overhead_ms": {"p50": h["p50_ms"] - ip["p50_ms"],
                                 "p99": h["p99_ms"] - ip["p99_ms"]},
            "grpc_overhead_ms": {"p50": g["p50_ms"] - ip["p50_ms"],
                                 "p99": g["p99_ms"] - ip["p99_ms"]}}


def _grpc_request(req: dict) -> pb.ActRequest:
    obs = np.asarray(req["observation"], np.float32)
    return pb.ActRequest(policy=req["policy"], sampler=req["sampler"],
                         leap_ratio=req.get("leap_ratio", 0.0), seed=req["seed"],
                         flat=pb.Tensor(shape=list(obs.shape), data=obs.ravel().tolist()))


async def _closed_loop(transport: str, port: int, req: dict, clients: int,
                       seconds: float) -> dict:
    stop = time.perf_counter() + seconds
    lat: list[float] = []
    batch: list[int] = []

    async def http_worker(c: httpx.AsyncClient):
        while time.perf_counter() < stop:
            t = time.perf_counter()
            r = await c.post("/act", json=req)
            lat.append((time.perf_counter() - t) * 1e3)
            batch.append(r.json()["batch_size"])

    async def grpc_worker(stub):
        msg = _grpc_request(req)
        while time.perf_counter() < stop:
            t = time.perf_counter()
            r = await stub.Act(msg, timeout=30)
            lat.append((time.perf_counter() - t) * 1e3)
            batch.append(r.batch_size)

    t0 = time.perf_counter()
    if transport == "http":
        limits = httpx.Limits(max_connections=clients)
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=30,
                                     limits=limits) as c:
            await asyncio.gather(*(http_worker(c) for _ in range(clients)))
    else:
        async with grpc.aio.insecure_channel(f"127.0.0.1:{port}") as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            await asyncio.gather(*(grpc_worker(stub) for _ in range(clients)))
    wall = time.perf_counter() - t0
    return {"clients": clients, "requests": len(lat), "rps": len(lat) / wall,
            "mean_batch": float(np.mean(batch)), **_stats(lat)}


def throughput(bundle: str, req: dict, seconds: float, levels: list[int]) -> dict:
    out = {}
    for mode, (mb, mw) in {"batching_on": (16, 2.0), "batching_off": (1, 0.0)}.items():
        srv = ServerProcess(bundle, mb, mw)
        try:
            out[mode] = {"max_batch": mb, "max_wait_ms": mw}
            for transport, port in (("http", srv.http), ("grpc", srv.grpc)):
                out[mode][transport] = [
                    asyncio.run(_closed_loop(transport, port, req, n, seconds)) for n in levels]
                for r in out[mode][transport]:
                    print(f"{mode:13s} {transport:4s} clients={r['clients']:2d} "
                          f"{r['rps']:7.1f} req/s  p50 {r['p50_ms']:6.1f} ms  "
                          f"p99 {r['p99_ms']:6.1f} ms  mean batch {r['mean_batch']:.1f}")
        finally:
            srv.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--policy", default=None, help="default: <task>-edm")
    ap.add_argument("--sampler", default="ragdp-ve")
    ap.add_argument("--leap-ratio", type=float, default=0.75)
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--out", default="bench/results/serving.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    b = load_bundle(args.bundle)
    name = args.policy or f"{b.manifest.task}-edm"
    p = b.policies[name.split("-", 1)[1]]
    obs = np.zeros((p.horizons.n_obs_steps, p.observation.dim), np.float32)
    req = {"policy": name, "observation": obs.tolist(), "sampler": args.sampler, "seed": 0}
    if args.sampler.startswith("ragdp"):
        req["leap_ratio"] = args.leap_ratio
    print("overhead ...")
    ov = overhead(args.bundle, name, req, args.requests)
    for k in ("in_process", "http", "grpc"):
        print(f"  {k:10s} p50 {ov[k]['p50_ms']:6.2f} ms  p99 {ov[k]['p99_ms']:6.2f} ms")
    print("throughput ...")
    tp = throughput(args.bundle, req, args.seconds, args.clients)
    write_json(args.out, {
        "machine": machine(), "bundle": str(args.bundle), "policy": name,
        "request": {k: v for k, v in req.items() if k != "observation"},
        "network": {"preset": p.spec.preset, "nfe": p.plan(args.sampler, None,
                                                           req.get("leap_ratio")).expected_nfe},
        "overhead": ov, "throughput": tp})


if __name__ == "__main__":
    main()
