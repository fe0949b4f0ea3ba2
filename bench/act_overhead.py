"""Where a lone /act request's time goes beyond the policy call, in one run: the client's wall
time, the server's own total (`timing_ms.total`: from the decoded request to the response
object), its compute (`retrieve + denoise`, in the inference thread) and its queue wait,
against `Policy.act` in this process on the same backend.

    python -m bench.act_overhead [--bundle models/square_ph] [--requests 400] \
        [--out bench/results/act_overhead.json]

transport = wall - server total (HTTP parsing, the guard middleware, JSON decode and
encode, the client), beside the floor of the same client against bench.echo (FastAPI and
uvicorn answering this server's own answer, canned); service = server total - compute
(validation, the hand-off to the inference thread and back, sessions, metrics); compute -
in-process = what running in the server's inference thread costs. One request at a time,
batching off (max wait 0), the bundle's default request on a knowledge-base window.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from bench.common import machine, wait_http, write_json
from ragdp.bundle import load_bundle
from ragdp.errors import cli
from ragdp.threads import set_threads

ROOT = Path(__file__).resolve().parents[1]


def echo_floor(url: str, body: bytes, n: int, proc: subprocess.Popen) -> float:
    """p50 ms of POST /act on bench.echo (FastAPI + uvicorn answering a canned body)."""
    wait_http(f"{url}/docs", proc, "bench.echo")
    times = []
    with httpx.Client(base_url=url) as client:
        for _ in range(n):
            t = time.perf_counter()
            client.post("/act", content=body, headers={"content-type": "application/json"})
            times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times[n // 8:])


@cli("python -m bench.act_overhead")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.act_overhead", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--requests", type=int, default=400)
    ap.add_argument("--port", type=int, default=18490)
    ap.add_argument("--out", type=Path, default=Path("bench/results/act_overhead.json"))
    args = ap.parse_args(argv)
    set_threads(1)
    cache = Path(tempfile.mkdtemp(prefix="ragdp-overhead-"))
    env = {**os.environ, "RAGDP_MAX_WAIT_MS": "0", "RAGDP_CACHE_DIR": str(cache)}
    url = f"http://127.0.0.1:{args.port}"
    srv = subprocess.Popen([sys.executable, "-m", "service", "--bundle", args.bundle,
                            "--http-port", str(args.port), "--grpc-port", str(args.port + 1),
                            "--log-level", "warning"], cwd=ROOT, env=env)
    try:
        wait_http(f"{url}/readyz", srv, "the server")
        bundle = load_bundle(args.bundle)
        policy = bundle.policies[bundle.manifest.default or next(iter(bundle.policies))]
        backend = policy.use_backend("auto", cache_dir=cache, threads=1)
        obs = policy.kb.embed.unnormalize(policy.kb.keys[500].reshape(2, -1)).astype(np.float32)
        body = json.dumps({"observation": obs.tolist(), "seed": 1}).encode()
        canned = cache / "response.json"
        canned.write_bytes(httpx.post(f"{url}/act", content=body, headers={
            "content-type": "application/json"}).raise_for_status().content)
        echo = subprocess.Popen([sys.executable, "-m", "bench.echo", "--http-port",
                                 str(args.port + 2), "--grpc-port", str(args.port + 3),
                                 "--response", str(canned)], cwd=ROOT, env=env)
        try:
            floor = echo_floor(f"http://127.0.0.1:{args.port + 2}", body, args.requests, echo)
        finally:
            echo.terminate()
            echo.wait(timeout=30)
        rows = []
        with httpx.Client(base_url=url) as client:
            for _ in range(args.requests):
                t = time.perf_counter()
                r = client.post("/act", content=body, headers={"content-type": "application/json"})
                wall = (time.perf_counter() - t) * 1e3
                tm = r.raise_for_status().json()["timing_ms"]
                rows.append((wall, tm["total"], tm["retrieve"] + tm["denoise"], tm["queue"]))
        plan = policy.plan()
        inproc = []
        for _ in range(args.requests):
            t = time.perf_counter()
            policy.act(obs[None], plan, [1])
            inproc.append((time.perf_counter() - t) * 1e3)
    finally:
        srv.terminate()
        srv.wait(timeout=30)
    skip = args.requests // 8                                   # warm-up
    med = [statistics.median(r[k] for r in rows[skip:]) for k in range(4)]
    local = statistics.median(inproc[skip:])
    result = {"machine": machine(), "bundle": args.bundle, "policy": policy.name,
              "request": {"sampler": plan.sampler, "nfe": plan.expected_nfe},
              "backend": backend.get("table") or backend["kind"], "requests": args.requests,
              "p50_ms": {"client_wall": med[0], "server_total": med[1], "compute": med[2],
                         "queue": med[3], "in_process": local, "http_echo_floor": floor},
              "split_ms": {"transport": med[0] - med[1],
                           "transport_over_echo_floor": med[0] - med[1] - floor,
                           "service": med[1] - med[2],
                           "compute_over_in_process": med[2] - local,
                           "total_over_in_process": med[0] - local}}
    write_json(args.out, result)
    print(json.dumps(result["p50_ms"], indent=1), json.dumps(result["split_ms"], indent=1))


if __name__ == "__main__":
    sys.exit(main())
