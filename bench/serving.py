"""What the server adds to a policy call, against the floors of its transports, measured in
one run on this machine.

    python -m bench.serving [--bundle models/square_ph] [--also models/pusht] [--backend auto]
        [--requests 300] [--seconds 5] [--clients 1 4 16 32] [--out bench/results/serving.json]

One request throughout: the bundle's default (its default policy and request; for the shipped
bundle ragdp-warm, 2 NFE, without a session) on an observation window from its knowledge base,
body and message encoded once. Sections:

- in-process: `Policy.act` on the server's backend at batch 1 (p50) and batch 16 (rows/s);
- one at a time, four servers up at once and the requests sent to them in turn (so that drift
  hits all four alike): the server with batching off and with it on (max batch 16, max wait
  2 ms, --also loaded), and two floors (bench/echo.py, same HTTP client and gRPC stub): a bare
  FastAPI/uvicorn and grpc.aio echo of the same body, and the same echo holding each request
  for the in-process p50 in a worker thread (what any server that computes in a thread pays
  on this machine beyond its computation);
- overhead: the batching-off p50 minus the in-process p50, against both floors;
- batching: the 1-client p50 with batching on against off;
- throughput: closed-loop clients (--clients) with batching on (the server's max wait, unless
  --max-wait-ms): requests/s, p50 / p99 latency, mean batch, against 1 client and against the
  in-process batch-16 rows/s (measured before and after these runs, their mean): over HTTP
  from kept-alive raw HTTP/1.1 connections (a client as cheap as wrk: robots do not share the
  server's cores), over httpx's AsyncClient beside it (what a Python client costs the shared
  cores), and over grpc.aio;
- memory: the resident set of the serving process (the supervisor's child; `rss_of` says
  which) with --bundle and --also loaded, and the supervisor's own beside it.

The server runs with 1 intra-op thread; so does the in-process reference. The clients share
the machine's cores with the server: on 2 cores they cap the throughput, and the JSON says
so. Targets (issue 17) are checked and printed; absolute times drift 2x on a shared VM, so the
comparisons are within this run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import httpx
import numpy as np

from bench.clients import closed_loop, free_port
from bench.common import machine, write_json
from ragdp.bundle import load_bundle
from ragdp.threads import set_threads
from ragdp_wire import contract as c
from ragdp_wire.v1 import policy_pb2_grpc as pb_grpc
from ragdp_wire.wire import to_json, to_message
from service.config import Settings

ROOT = Path(__file__).resolve().parents[1]
TRANSPORTS = ("http", "httpx", "grpc")
"""The throughput's clients: kept-alive HTTP/1.1 connections (bench.clients.Connection, what
the server is measured with), httpx's AsyncClient (what a Python client costs beside it) and
grpc.aio."""


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean()), "runs": len(a)}


def settled(r) -> bool:
    """A /readyz answer of a server that is ready and no longer building its engines (fast
    start serves on the eager network meanwhile: not what a bench measures)."""
    if r.status_code != 200:
        return False
    try:
        return r.json().get("engines") != "building"
    except ValueError:
        return True


class Process:
    """A server (python -m service) or an echo (python -m bench.echo) on free ports."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None, tree: Path = ROOT,
                 log: Path | None = None, scheme: str = "http", verify=True):
        """`tree`: the source tree to run from (bench.ab_servers runs two); `log`: a file for
        its output (else inherited); `scheme` and `verify`: https and its CA context."""
        self.scheme, self.verify = scheme, verify
        self.http, self.grpc = free_port(), free_port()
        env = {**os.environ, "PYTHONPATH": str(tree), "RAGDP_LOG_LEVEL": "warning",
               "RAGDP_HTTP_PORT": str(self.http), "RAGDP_GRPC_PORT": str(self.grpc),
               **(env or {})}
        argv = [a.replace("{http}", str(self.http)).replace("{grpc}", str(self.grpc))
                for a in argv]
        out = None if log is None else open(log, "ab")      # noqa: SIM115 - the child's
        self.proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=tree, env=env,
                                     stdout=out, stderr=out)
        if out is not None:
            out.close()
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                if settled(httpx.get(f"{self.url}/readyz", timeout=1, verify=self.verify)):
                    return
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError(f"{argv} exited with {self.proc.returncode}")
            time.sleep(0.1)
        self.close()
        raise RuntimeError(f"{argv} did not become ready")

    @property
    def url(self) -> str:
        return f"{self.scheme}://127.0.0.1:{self.http}"

    def serving_pid(self) -> int:
        """The process that serves: a supervised `python -m service` (the default) forks it
        and only supervises; one process (RAGDP_SUPERVISE=0, the echo) serves itself."""
        pid = self.proc.pid
        try:
            kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        except OSError:
            return pid
        return int(kids[0]) if kids else pid

    def rss_mib(self, pid: int | None = None) -> float:
        """The resident set of the serving process (or of `pid`)."""
        pid = self.serving_pid() if pid is None else pid
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def memory(self) -> dict:
        """Which process rss_mib measured, and the supervisor's own beside it."""
        serving = self.serving_pid()
        out = {"rss_mib": self.rss_mib(serving),
               "rss_of": "the serving process (the supervisor's child)"
               if serving != self.proc.pid else "the server (one process)"}
        if serving != self.proc.pid:
            out["supervisor_rss_mib"] = self.rss_mib(self.proc.pid)
        return out

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def default_request(bundle: str) -> tuple:
    """(policy, served name, window, HTTP body, gRPC message): the bundle's default policy and
    request on the knowledge base's middle window, seed 0, encoded once."""
    b = load_bundle(bundle)
    policy = b.policies[b.manifest.default or next(iter(b.policies))]
    kb = policy.kb
    key = kb.keys[len(kb) // 2].reshape(policy.horizons.n_obs_steps, -1)
    window = np.asarray(kb.embed.unnormalize(key), dtype=np.float32)
    served = f"{b.manifest.task}-{policy.name}"
    req = c.ActRequest(observation=window, policy=served, seed=0)
    return policy, served, window, json.dumps(to_json(req, drop_unset=True)).encode(), \
        to_message(req)


def server(bundles: list[str], backend: str, max_batch: int, max_wait_ms: float) -> Process:
    args = ["service"] + [a for b in bundles for a in ("--bundle", b)]
    return Process(args, {"RAGDP_MAX_BATCH": str(max_batch), "RAGDP_MAX_WAIT_MS": str(max_wait_ms),
                          "RAGDP_QUEUE_SIZE": "512", "RAGDP_TORCH_THREADS": "1",
                          "RAGDP_BACKEND": backend, "RAGDP_MAX_CONNECTIONS": "4096"})


def one_at_a_time(targets: dict[str, tuple[str, str]], body: bytes, msg, n: int,
                  servers: tuple[str, ...] = (), warmup: int = 10) -> dict:
    """p50 etc. of /act and gRPC Act per target (name -> (url, grpc target)), one request at
    a time, the targets in turn (rotated each round). For the `servers` (not the echoes, whose
    timings are canned), also per transport: `_total` (the server's `timing_ms.total`),
    `_compute` (its retrieve + denoise), `_around` (wall minus compute), `_transport` (wall
    minus total) and `_service` (total minus compute)."""
    names = list(targets)
    http = {k: httpx.Client(base_url=targets[k][0], timeout=30) for k in names}
    chans = {k: grpc.insecure_channel(targets[k][1]) for k in names}
    stubs = {k: pb_grpc.PolicyServiceStub(ch) for k, ch in chans.items()}
    rows: dict = {k: {"http": [], "grpc": []} for k in names}      # (wall, total, compute)
    try:
        for i in range(n + warmup):
            for k in names[i % len(names):] + names[:i % len(names)]:
                t = time.perf_counter()
                r = http[k].post("/act", content=body, headers={"content-type": "application/json"})
                dt = (time.perf_counter() - t) * 1e3
                assert r.status_code == 200, r.text
                t = time.perf_counter()
                g = stubs[k].Act(msg, timeout=30)
                gt = (time.perf_counter() - t) * 1e3
                if i >= warmup:
                    tm, gm = r.json()["timing_ms"], g.timing_ms
                    rows[k]["http"].append((dt, tm["total"], tm["retrieve"] + tm["denoise"]))
                    rows[k]["grpc"].append((gt, gm.total, gm.retrieve + gm.denoise))
    finally:
        for k in names:
            http[k].close()
            chans[k].close()
    out: dict = {}
    for k in names:
        out[k] = {}
        for tr, rr in rows[k].items():
            out[k][tr] = _stats([w for w, _, _ in rr])
            if k in servers:
                out[k][f"{tr}_total"] = _stats([t for _, t, _ in rr])
                out[k][f"{tr}_compute"] = _stats([c for _, _, c in rr])
                out[k][f"{tr}_around"] = _stats([w - c for w, _, c in rr])
                out[k][f"{tr}_transport"] = _stats([w - t for w, t, _ in rr])
                out[k][f"{tr}_service"] = _stats([t - c for _, t, c in rr])
    return out


async def _closed_loop(transport: str, proc: Process, body: bytes, msg, clients: int,
                       seconds: float, processes: int | None = None) -> dict:
    lat, batch, wall = await closed_loop(transport, proc.url, f"127.0.0.1:{proc.grpc}", body,
                                         msg, clients, seconds, timeout_s=30,
                                         processes=processes)
    return {"clients": clients, "requests": len(lat), "rps": len(lat) / wall,
            "mean_batch": float(np.mean(batch)), **_stats(lat)}


class InProcess:
    """`Policy.act` on the server's backend in this process (1 thread), built once, so that
    its rows/s can be measured again after the servers' runs (the VM drifts)."""

    def __init__(self, bundle: str, policy_name: str, backend: str, window: np.ndarray):
        set_threads(1)
        self.policy = load_bundle(bundle).policies[policy_name]
        if backend != "eager":
            self.policy.use_backend(backend, cache_dir=Path(tempfile.gettempdir())
                                    / "ragdp-bench-cache")
        self.plan, self.window = self.policy.plan(), window

    def measure(self, b: int, n: int) -> dict:
        """Batch `b`: `n` timed calls at batch 1, n / 8 (at least 20) at a larger batch."""
        obs = np.repeat(self.window[None], b, axis=0)
        for _ in range(5):
            self.policy.act(obs, self.plan, list(range(b)))
        ms = []
        for _ in range(n if b == 1 else max(20, n // 8)):
            t = time.perf_counter()
            self.policy.act(obs, self.plan, list(range(b)))
            ms.append((time.perf_counter() - t) * 1e3)
        return {**_stats(ms), "rows_per_s": b * 1e3 / float(np.median(ms))}


def in_process(ref: InProcess, n: int) -> dict:
    return {"backend": ref.policy.backend.describe(), "batch_1": ref.measure(1, n),
            "batch_16": ref.measure(16, n)}


def b16_rows_per_s(r: dict) -> float:
    """The in-process batch-16 rate the throughput is compared with: the mean of its
    measurements before and after the throughput runs."""
    return float(np.mean([r["in_process"]["batch_16"]["rows_per_s"],
                          r["in_process_after"]["batch_16"]["rows_per_s"]]))


def targets(r: dict) -> dict:
    ip = r["in_process"]["batch_1"]["p50_ms"]
    t = {}
    for tr, limit in (("http", 1.0), ("grpc", 0.5)):
        over = r["overhead"][tr]["p50_ms"] - ip
        floor = r["floors"][tr]["p50_ms"]
        held = r["held_floors"][tr]["p50_ms"] - r["held_floors"]["hold_ms"]
        around = r["overhead"][f"{tr}_around"]["p50_ms"]
        t[f"{tr}_overhead_within_{limit}_ms_of_floor"] = {
            "overhead_ms": over, "floor_ms": floor, "met": over - floor <= limit}
        # what the server adds around its own computation, against an echo that holds each
        # request as long in a worker thread
        t[f"{tr}_around_compute_within_{limit}_ms_of_held_floor"] = {
            "around_compute_ms": around, "held_floor_ms": held, "met": around - held <= limit}
    for tr in r["throughput"]:
        rows = {x["clients"]: x for x in r["throughput"][tr]}
        if 1 in rows and 16 in rows:
            gain = rows[16]["rps"] / rows[1]["rps"]
            share = rows[16]["rps"] / b16_rows_per_s(r)
            tail = rows[16]["p99_ms"] / rows[16]["p50_ms"]
            t[f"{tr}_16_clients"] = {"x_one_client": gain, "share_of_in_process_b16": share,
                                     "p99_over_p50": tail,
                                     "met": gain >= 5 and share >= 0.8 and tail <= 3}
        if tr not in r["batching_1_client"]:
            continue
        gap = r["batching_1_client"][tr]["on_p50_ms"] - r["batching_1_client"][tr]["off_p50_ms"]
        t[f"{tr}_1_client_batching_gap"] = {"ms": gap, "met": gap <= 1.0}
    t["rss_both_bundles"] = {"mib": r["rss_mib"], "met": r["rss_mib"] <= 1024}
    return t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.serving", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--also", nargs="*", default=["models/pusht"],
                    help="more bundles the server loads (for the memory figure)")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16, 32])
    ap.add_argument("--client-processes", type=int, default=None,
                    help="client processes for the throughput runs (default: one per 8 clients)")
    ap.add_argument("--max-wait-ms", type=float, default=Settings().max_wait_ms,
                    help="the batching server's RAGDP_MAX_WAIT_MS (default: the server's)")
    ap.add_argument("--out", default="bench/results/serving.json")
    args = ap.parse_args(argv)
    policy, served, window, body, msg = default_request(args.bundle)
    pname = policy.name
    res: dict = {"machine": machine(), "bundle": args.bundle, "policy": served,
                 "request": policy.describe()["defaults"], "backend_setting": args.backend,
                 "clients_share_the_cores": os.cpu_count()}

    print("in-process ...", file=sys.stderr)
    ref = InProcess(args.bundle, pname, args.backend, window)
    res["in_process"] = in_process(ref, args.requests)
    hold_ms = res["in_process"]["batch_1"]["p50_ms"]
    off = server([args.bundle], args.backend, 1, 0.0)
    on = server([args.bundle, *args.also], args.backend, 16, args.max_wait_ms)
    res["max_wait_ms"] = args.max_wait_ms
    procs = [off, on]
    try:
        mem = on.memory()
        res["rss_mib"], res["rss_of"] = mem["rss_mib"], mem["rss_of"]
        if "supervisor_rss_mib" in mem:
            res["supervisor_rss_mib"] = mem["supervisor_rss_mib"]
        canned = httpx.post(f"{off.url}/act", content=body,
                            headers={"content-type": "application/json"}).content
        with tempfile.NamedTemporaryFile(suffix=".json") as f:
            f.write(canned)
            f.flush()
            echo = ["bench.echo", "--http-port", "{http}", "--grpc-port", "{grpc}",
                    "--response", f.name]
            procs.append(Process(echo))
            procs.append(Process([*echo, "--hold-ms", f"{hold_ms:.3f}"]))
        targets_ = dict(zip(("off", "on", "echo", "held"),
                            ((p.url, f"127.0.0.1:{p.grpc}") for p in procs)))
        print("one at a time: batching off / on, echo floors ...", file=sys.stderr)
        one = one_at_a_time(targets_, body, msg, args.requests, servers=("off", "on"))
        res["overhead"], res["floors"] = one["off"], one["echo"]
        res["held_floors"] = {**one["held"], "hold_ms": hold_ms}
        res["batching_1_client"] = {
            tr: {"on_p50_ms": one["on"][tr]["p50_ms"], "off_p50_ms": one["off"][tr]["p50_ms"]}
            for tr in ("http", "grpc")}
        for p in procs[:1] + procs[2:]:
            p.close()
        print("throughput ...", file=sys.stderr)
        res["throughput"] = {tr: [asyncio.run(_closed_loop(tr, on, body, msg, n, args.seconds,
                                                           args.client_processes))
                                  for n in args.clients] for tr in TRANSPORTS}
        res["rss_mib_after_load"] = on.rss_mib()
        res["in_process_after"] = {"batch_16": ref.measure(16, args.requests)}
    finally:
        for p in procs:
            p.close()
    res["targets"] = targets(res)
    _print(res)
    write_json(args.out, res)
    return 0


def _print(r: dict) -> None:
    ip = r["in_process"]
    print(f"in-process Policy.act: batch 1 p50 {ip['batch_1']['p50_ms']:.2f} ms, batch 16 "
          f"{ip['batch_16']['rows_per_s']:.0f} rows/s before the throughput runs, "
          f"{r['in_process_after']['batch_16']['rows_per_s']:.0f} after "
          f"({ip['backend'].get('kind')})")
    for tr in ("http", "grpc"):
        print(f"{tr:4s} one at a time p50 {r['overhead'][tr]['p50_ms']:.2f} ms "
              f"(echo floor {r['floors'][tr]['p50_ms']:.2f} ms, held "
              f"{r['held_floors'][tr]['p50_ms']:.2f} ms for {r['held_floors']['hold_ms']:.2f}); "
              f"batching on {r['batching_1_client'][tr]['on_p50_ms']:.2f} ms")
        o, h = r["overhead"], r["held_floors"]
        print(f"     split (p50): transport {o[tr + '_transport']['p50_ms']:.2f} ms (held echo "
              f"minus its hold {h[tr]['p50_ms'] - h['hold_ms']:.2f}), service "
              f"{o[tr + '_service']['p50_ms']:.2f}, compute {o[tr + '_compute']['p50_ms']:.2f} "
              f"(in-process {ip['batch_1']['p50_ms']:.2f})")
    for tr in r["throughput"]:
        for x in r["throughput"][tr]:
            print(f"{tr:5s} {x['clients']:3d} clients {x['rps']:7.1f} req/s  "
                  f"p50 {x['p50_ms']:6.1f} p99 {x['p99_ms']:6.1f} ms  "
                  f"mean batch {x['mean_batch']:.1f}")
    print(f"server RSS {r['rss_mib']:.0f} MiB ({r.get('rss_of', 'the server')}"
          + (f"; the supervisor's {r['supervisor_rss_mib']:.0f} MiB"
             if "supervisor_rss_mib" in r else "") + ")")
    for k, v in r["targets"].items():
        print(f"  {'met' if v['met'] else 'NOT met'}: {k} {v}")


if __name__ == "__main__":
    sys.exit(main())
