"""Two versions of the server, side by side in one run: a server from each source tree (e.g. a
`git worktree` of the last commit and the working tree), both up at once, one request at a
time to each in turn over HTTP and gRPC, so that the VM's drift hits both alike.

    git worktree add /tmp/base HEAD
    python -m bench.ab_servers --tree /tmp/base --tree . [--requests 300] \
        [--env-a K=V ...] [--env-b K=V ...] [--out bench/results/ab_servers.json]

Per transport and tree: the p50 of the client's wall time, of the server's `timing_ms.total`
and of its compute (retrieve + denoise), and of wall minus compute (what the server adds
around its computation); B - A for each. The bundle's default request on a knowledge-base
window, batching off, 1 intra-op thread. With one tree twice (A/A) the differences show the
noise of the comparison (here ~0.01-0.07 ms).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import numpy as np

from bench.clients import free_port
from bench.common import machine, wait_http, write_json
from proto import contract as c
from proto.ragdp.v1 import policy_pb2_grpc as pb_grpc
from proto.wire import to_message
from ragdp.bundle import load_bundle
from ragdp.errors import cli

ROOT = Path(__file__).resolve().parents[1]


def _env(pairs: list[str]) -> dict[str, str]:
    out = {}
    for p in pairs:
        k, sep, v = p.partition("=")
        if not sep:
            raise SystemExit(f"--env-a/--env-b take KEY=VALUE, got {p!r}")
        out[k] = v
    return out


@cli("python -m bench.ab_servers")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.ab_servers", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", type=Path, required=True,
                    help="a source tree to run `python -m service` from (twice: A, then B)")
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--env-a", nargs="*", default=[], help="KEY=VALUE for server A")
    ap.add_argument("--env-b", nargs="*", default=[], help="KEY=VALUE for server B")
    ap.add_argument("--out", type=Path, default=Path("bench/results/ab_servers.json"))
    args = ap.parse_args(argv)
    if len(args.tree) != 2:
        raise SystemExit("give --tree twice: A (the baseline), then B")
    b = load_bundle(args.bundle)
    policy = b.policies[b.manifest.default or next(iter(b.policies))]
    served = f"{b.manifest.task}-{policy.name}"
    key = policy.kb.keys[len(policy.kb) // 2].reshape(policy.horizons.n_obs_steps, -1)
    obs = np.asarray(policy.kb.embed.unnormalize(key), dtype=np.float32)
    body = json.dumps({"observation": obs.tolist(), "policy": served, "seed": 0}).encode()
    msg = to_message(c.ActRequest(observation=obs, policy=served, seed=0))
    bundle = str(Path(args.bundle).resolve())
    procs, ports = [], []
    try:
        for tree, extra in zip(args.tree, (_env(args.env_a), _env(args.env_b))):
            tree = tree.resolve()
            http, grpc_port = free_port(), free_port()
            env = {**os.environ, "PYTHONPATH": str(tree), "RAGDP_MAX_WAIT_MS": "0",
                   "RAGDP_TORCH_THREADS": "1", "RAGDP_LOG_LEVEL": "warning", **extra}
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "service", "--bundle", bundle, "--http-port", str(http),
                 "--grpc-port", str(grpc_port)], cwd=tree, env=env))
            ports.append((http, grpc_port))
        for (http, _), p in zip(ports, procs):
            wait_http(f"http://127.0.0.1:{http}/readyz", p, "a server")
        clients = [httpx.Client(base_url=f"http://127.0.0.1:{h}", timeout=30) for h, _ in ports]
        chans = [grpc.insecure_channel(f"127.0.0.1:{g}") for _, g in ports]
        stubs = [pb_grpc.PolicyServiceStub(ch) for ch in chans]
        rows: dict = {tr: [[], []] for tr in ("http", "grpc")}     # (wall, total, compute)
        for i in range(args.requests + 40):
            for j in ((0, 1) if i % 2 else (1, 0)):
                t = time.perf_counter()
                r = clients[j].post("/act", content=body,
                                    headers={"content-type": "application/json"})
                wall = (time.perf_counter() - t) * 1e3
                tm = r.raise_for_status().json()["timing_ms"]
                t = time.perf_counter()
                g = stubs[j].Act(msg, timeout=30)
                gwall = (time.perf_counter() - t) * 1e3
                if i >= 40:
                    rows["http"][j].append((wall, tm["total"], tm["retrieve"] + tm["denoise"]))
                    gt = g.timing_ms
                    rows["grpc"][j].append((gwall, gt.total, gt.retrieve + gt.denoise))
        for x in clients + chans:
            x.close()
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=60)
    result: dict = {"machine": machine(), "bundle": args.bundle, "policy": served,
                    "trees": [str(t) for t in args.tree], "env": [args.env_a, args.env_b],
                    "requests": args.requests}
    for tr, per in rows.items():
        out = {}
        for name, f in (("wall", lambda r: r[0]), ("total", lambda r: r[1]),
                        ("compute", lambda r: r[2]), ("around_compute", lambda r: r[0] - r[2])):
            a, bb = (statistics.median(f(r) for r in per[j]) for j in (0, 1))
            out[name] = {"a_ms": a, "b_ms": bb, "b_minus_a_ms": bb - a}
            print(f"{tr:4s} {name:15s} A {a:7.3f}  B {bb:7.3f}  B-A {bb - a:+.3f} ms")
        result[tr] = out
    write_json(args.out, result)


if __name__ == "__main__":
    sys.exit(main())
