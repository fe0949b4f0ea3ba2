"""Throughput of `python -m service.ray` at 1 and 2 replicas beside `python -m service`, and
the capacity model's inputs and prediction (docs/scaling.md), measured in one run.

    python -m bench.ray_serving [--bundle models/square_ph] [--replicas 1 2] [--clients 1 8 16]
        [--seconds 4] [--out bench/results/ray_serving.json]

- per sampler: in-process `Policy.act` of the bundle's default policy, 1 torch thread, at
  batch 1, 4, 8, 16: chunks/s and actions/s (x T_a) of one replica's core;
- per deployment (the plain server; Ray Serve with N replicas on a local 2-CPU cluster, each
  replica 1 CPU): closed-loop clients (--clients) over HTTP (Serve's proxy) and gRPC (the
  front) with batching on (max batch 16, max wait 2 ms): requests/s, actions/s, p50 / p99,
  mean batch, and the CPU time each server process spent per request (replicas, Serve's HTTP
  proxy, the gRPC front, Ray's controller);
- the capacity model (docs/scaling.md) from those CPU costs: N replicas on their own cores,
  and on this machine's shared cores, beside what was measured.

On a 2-core machine the clients, the proxy, the front and the replicas share two cores: two
replicas cannot double anything here, and the JSON records the load average before each run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.clients import closed_loop, free_port, serving
from bench.common import machine, write_json
from ragdp_wire import contract as c
from ragdp_wire.wire import to_json, to_message

ROOT = Path(__file__).resolve().parents[1]
SAMPLERS = {"base dpmpp-40": dict(sampler="dpmpp", num_steps=40),
            "ragdp-ve r=0.875 (5 NFE)": dict(sampler="ragdp-ve", num_steps=40, leap_ratio=0.875),
            "dpmpp-5": dict(sampler="dpmpp", num_steps=5)}
ROLES = {"ray::ServeReplica:ragdp:PolicyReplica": "replicas", "ray::ProxyActor": "http_proxy",
         "ray::ServeReplica:ragdp-grpc:GrpcFront": "grpc_front",
         "ray::ServeController": "controller"}


def _tree(root: int) -> list[tuple[int, str]]:
    """(pid, command line) of root and its descendants."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                parent[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1]
                                     .split()[1])
            except OSError:
                pass
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        try:
            out.append((pid, Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
                        .decode(errors="replace")))
        except OSError:
            continue
        todo += [p for p, pp in parent.items() if pp == pid]
    return out


def _cpu_s(pid: int) -> float:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def cpu_by_role(root: int) -> dict[str, float]:
    out: dict[str, float] = {}
    for pid, cmd in _tree(root):
        role = next((r for prefix, r in ROLES.items() if cmd.startswith(prefix)),
                    "server" if pid == root else None)
        if role:
            out[role] = out.get(role, 0.0) + _cpu_s(pid)
    return out


class Deployment:
    """`python -m service` or `python -m service.ray --replicas N` on free ports."""

    def __init__(self, bundle: str, replicas: int | None):
        self.http, self.grpc = free_port(), free_port()
        argv = ["service", "--bundle", bundle, "--http-port", str(self.http), "--grpc-port",
                str(self.grpc), "--max-batch", "16", "--max-wait-ms", "2", "--queue-size",
                "512", "--torch-threads", "1", "--log-level", "warning"]
        if replicas:
            argv[0] = "service.ray"
            argv += ["--replicas", str(replicas), "--replica-cpus", "1", "--num-cpus", "2",
                     "--address", "local"]
        self.name = f"ray, {replicas} replica(s)" if replicas else "python -m service"
        self.proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if self.ready():
                time.sleep(2)           # let start-up work (backend measurements, logs) end
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"{argv} exited with {self.proc.returncode}")
            time.sleep(0.5)
        self.close()
        raise RuntimeError(f"{argv} did not become ready")

    def ready(self) -> bool:
        """/readyz 200 and gRPC health SERVING."""
        return serving(f"http://127.0.0.1:{self.http}", f"127.0.0.1:{self.grpc}")

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(120)
        except subprocess.TimeoutExpired:
            self.proc.kill()


async def load_run(dep: Deployment, transport: str, body: bytes, msg, clients: int,
                   seconds: float) -> dict:
    me0 = resource.getrusage(resource.RUSAGE_SELF)
    ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu0 = cpu_by_role(dep.proc.pid)
    lat, batch, wall = await closed_loop(transport, f"http://127.0.0.1:{dep.http}",
                                         f"127.0.0.1:{dep.grpc}", body, msg, clients, seconds,
                                         timeout_s=60)
    cpu1 = cpu_by_role(dep.proc.pid)
    me1 = resource.getrusage(resource.RUSAGE_SELF)
    ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)       # the client processes, reaped
    cpu1["clients"] = me1.ru_utime + me1.ru_stime + ch1.ru_utime + ch1.ru_stime
    cpu0["clients"] = me0.ru_utime + me0.ru_stime + ch0.ru_utime + ch0.ru_stime
    n = max(1, len(lat))
    a = np.asarray(lat)
    return {"transport": transport, "clients": clients, "requests": len(lat),
            "rps": len(lat) / wall, "mean_batch": float(np.mean(batch)),
            "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "cpu_ms_per_request": {k: 1e3 * (cpu1.get(k, 0.0) - cpu0.get(k, 0.0)) / n
                                   for k in cpu1}}


def in_process(bundle: str, n: int) -> dict:
    """One replica's core: rows/s of the default policy per sampler and batch size."""
    from ragdp.bundle import load_bundle
    from ragdp.threads import set_threads
    from service.config import Settings
    set_threads(1)
    b = load_bundle(bundle)
    policy = b.policies[b.manifest.default]
    s = Settings()                  # the server's backend (auto: the fastest measured engine)
    backend = policy.use_backend(s.backend, cache_dir=s.cache_path, precision=s.precision,
                                 threads=1, buckets=(1, 2, 4, 8, 16))
    kb = policy.kb
    window = np.asarray(kb.embed.unnormalize(kb.keys[len(kb) // 2].reshape(
        policy.horizons.n_obs_steps, -1)), np.float32)
    t_a = policy.horizons.n_action_steps
    out: dict = {}
    for name, kw in SAMPLERS.items():
        plan = policy.plan(**kw)
        rows = {}
        for bs in (1, 4, 8, 16):
            obs = np.repeat(window[None], bs, axis=0)
            for _ in range(3):
                policy.act(obs, plan, list(range(bs)))
            ms = []
            for _ in range(max(5, n // bs)):
                t = time.perf_counter()
                policy.act(obs, plan, list(range(bs)))
                ms.append((time.perf_counter() - t) * 1e3)
            p50 = float(np.median(ms))
            rows[bs] = {"p50_ms": p50, "chunks_per_s": bs * 1e3 / p50,
                        "actions_per_s": bs * t_a * 1e3 / p50}
        out[name] = {"nfe": plan.expected_nfe, "by_batch": rows}
    return {"policy": f"{b.manifest.task}-{b.manifest.default}", "n_action_steps": t_a,
            "backend": backend.get("table") or backend.get("kind"), "window": window,
            "samplers": out}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.ray_serving", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--replicas", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 8, 16])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--requests", type=int, default=160, help="in-process calls per size")
    ap.add_argument("--out", default="bench/results/ray_serving.json")
    args = ap.parse_args(argv)
    print("in-process ...", file=sys.stderr)
    ip = in_process(args.bundle, args.requests)
    window = ip.pop("window")
    default = "ragdp-ve r=0.875 (5 NFE)"
    req = c.ActRequest(observation=window, policy=ip["policy"], seed=0)   # the default request
    body, msg = json.dumps(to_json(req, drop_unset=True)).encode(), to_message(req)
    res: dict = {"machine": machine(), "bundle": args.bundle, "request": default,
                 "in_process": ip, "deployments": []}
    t_a = ip["n_action_steps"]
    for replicas in [None, *args.replicas]:
        dep = Deployment(args.bundle, replicas)
        try:
            print(f"{dep.name} ...", file=sys.stderr)
            runs = []
            for tr in ("http", "grpc"):
                for n in args.clients:
                    load = os.getloadavg()[0]
                    r = asyncio.run(load_run(dep, tr, body, msg, n, args.seconds))
                    r["actions_per_s"] = r["rps"] * t_a
                    r["load_avg_1m_before"] = load
                    runs.append(r)
            res["deployments"].append({"name": dep.name, "replicas": replicas or 1,
                                       "ray": bool(replicas), "runs": runs})
        finally:
            dep.close()
    res["model"] = capacity_model(res, max(args.clients))
    _print(res)
    write_json(args.out, res)
    return 0


INGRESS = {"http": "http_proxy", "grpc": "grpc_front"}


def capacity_model(res: dict, clients: int) -> dict:
    """docs/scaling.md's model from this run's CPU costs, at `clients` closed-loop clients: a
    replica on its own core serves 1000 / c_replica requests/s (c_replica: its CPU ms per
    request, Serve's share included); N replicas N times that; on this machine all the
    processes share `cores`, so requests/s <= cores * 1000 / (CPU ms per request of every
    process: replicas, ingress, Ray's controller, the clients)."""
    cores = os.cpu_count() or 1
    one = next(d for d in res["deployments"] if d["ray"] and d["replicas"] == 1)
    out = {"cores": cores, "clients": clients, "transports": {}}
    for tr in ("http", "grpc"):
        base = next(r for r in one["runs"] if r["transport"] == tr and r["clients"] == clients)
        c_rep = base["cpu_ms_per_request"]["replicas"]
        rows = []
        for d in (d for d in res["deployments"] if d["ray"]):
            run = next(r for r in d["runs"] if r["transport"] == tr and r["clients"] == clients)
            cpu = run["cpu_ms_per_request"]
            own_cores = d["replicas"] * 1000 / c_rep
            shared = cores * 1000 / sum(v for k, v in cpu.items() if k != "server")
            rows.append({"replicas": d["replicas"], "predicted_rps_own_cores": own_cores,
                         "predicted_rps_this_machine": min(own_cores, shared),
                         "measured_rps": run["rps"]})
        out["transports"][tr] = {
            "c_replica_ms": c_rep, "c_ingress_ms": base["cpu_ms_per_request"][INGRESS[tr]],
            "c_clients_ms": base["cpu_ms_per_request"]["clients"], "rows": rows}
    return out


def _print(r: dict) -> None:
    ip = r["in_process"]
    print(f"one replica's core, {ip['policy']} (T_a = {ip['n_action_steps']}), actions/s "
          f"at batch 1 / 4 / 8 / 16:")
    for name, s in ip["samplers"].items():
        rates = " / ".join(f"{v['actions_per_s']:.0f}" for v in s["by_batch"].values())
        print(f"  {name:26s} {rates}")
    for d in r["deployments"]:
        print(d["name"])
        for x in d["runs"]:
            cpu = ", ".join(f"{k} {v:.1f}" for k, v in x["cpu_ms_per_request"].items())
            print(f"  {x['transport']:4s} {x['clients']:3d} clients {x['rps']:6.1f} req/s "
                  f"({x['actions_per_s']:6.0f} actions/s) p50 {x['p50_ms']:6.1f} p99 "
                  f"{x['p99_ms']:6.1f} ms batch {x['mean_batch']:.1f}; CPU ms/request: {cpu}")
    m = r["model"]
    print(f"capacity model at {m['clients']} clients ({m['cores']} cores here):")
    for tr, t in m["transports"].items():
        print(f"  {tr}: c_replica {t['c_replica_ms']:.1f} ms, c_ingress {t['c_ingress_ms']:.1f} "
              f"ms, c_clients {t['c_clients_ms']:.1f} ms per request")
        for row in t["rows"]:
            print(f"    {row['replicas']} replica(s): predicted "
                  f"{row['predicted_rps_own_cores']:.0f} req/s on own cores, "
                  f"{row['predicted_rps_this_machine']:.0f} here; measured "
                  f"{row['measured_rps']:.0f}")


if __name__ == "__main__":
    sys.exit(main())
