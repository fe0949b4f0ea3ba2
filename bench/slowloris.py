"""Connection-level attacks on the HTTP port, and what a well-behaved robot sees meanwhile
(issue 26's probe, reproducible): one server per source tree (e.g. the commit before the
connection guard, then the working tree), each attacked in turn.

    git archive HEAD~1 | (mkdir -p /tmp/before && tar -x -C /tmp/before)
    python -m bench.slowloris --tree before=/tmp/before --tree after=. [--seconds 15] \
        [--sockets 1030] [--front nginx] [--out bench/results/slowloris.json]

Per scenario the attack runs for a ramp (3 s), then for `--seconds` while a robot calls /act
in a closed loop on one keep-alive connection (the bundle's default request, 20 Hz) and an
orchestrator probes /healthz on a fresh connection every 0.5 s:

- `baseline`: no attack;
- `slow_headers`: `--sockets` connections send a partial request and then one header byte
  every 2 s, reconnecting whenever the server closes them;
- `body_trickle`: as many send complete headers (Content-Length 1 MB) and then one body byte
  every 3 s;
- `idle`: as many connect and send nothing;
- `huge_header`: 8 connections stream an endless header at 6 MB/s each (reconnecting when
  cut, within the same rate).

Attackers connect from 16 loopback addresses (127.0.0.2-17; the robot is 127.0.0.1), so that
per-client limits alone cannot stop them. Reported per scenario: the robot's answers by status,
its p50 / p99 (and p99 over the baseline's), errors; the probes by status; the server's RSS
(start, max); the attack's connections (opened, closed by the server, most held at once).
With `--front nginx` (Debian's nginx on PATH) each tree's server is measured behind nginx too.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import resource
import shutil
import subprocess
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np

from bench.clients import free_port
from bench.common import machine, write_json
from bench.serving import Process, default_request
from ragdp.errors import cli

SOURCES = [f"127.0.0.{i}" for i in range(2, 18)]
SCENARIOS = ("baseline", "slow_headers", "body_trickle", "idle", "huge_header")
RAMP_S = 3.0


class Stats:
    def __init__(self) -> None:
        self.opened = self.closed = self.failed = self.held = self.held_max = 0

    def up(self) -> None:
        self.opened += 1
        self.held += 1
        self.held_max = max(self.held_max, self.held)

    def down(self) -> None:
        self.closed += 1
        self.held -= 1


async def _until_closed(reader: asyncio.StreamReader, seconds: float) -> bool:
    """True when the server closed the connection within `seconds` (anything it sends, e.g. a
    408 or 431, is read and dropped)."""
    try:
        data = await asyncio.wait_for(reader.read(65536), seconds)
    except TimeoutError:
        return False
    except OSError:
        return True
    if not data:
        return True
    return await _until_closed(reader, 0.05)


HEADER_RATE = 6e6          # bytes/s each huge_header connection sends, reconnections included


async def attacker(kind: str, source: str, port: int, stop: asyncio.Event, stats: Stats) -> None:
    loop = asyncio.get_running_loop()
    start, sent = loop.time(), 0
    while not stop.is_set():
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port,
                                                          local_addr=(source, 0))
        except OSError:
            stats.failed += 1
            await asyncio.sleep(0.5)
            continue
        stats.up()
        try:
            if kind == "slow_headers":
                writer.write(b"POST /act HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                while not stop.is_set() and not await _until_closed(reader, 2.0):
                    writer.write(b"a")
            elif kind == "body_trickle":
                writer.write(b"POST /act HTTP/1.1\r\nHost: x\r\ncontent-type: application/json"
                             b"\r\ncontent-length: 1000000\r\n\r\n{")
                while not stop.is_set() and not await _until_closed(reader, 3.0):
                    writer.write(b" ")
            elif kind == "idle":
                while not stop.is_set() and not await _until_closed(reader, 1.0):
                    pass
            elif kind == "huge_header":
                writer.write(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
                chunk = b"a" * 65536
                while not stop.is_set():
                    writer.write(chunk)
                    await writer.drain()
                    sent += len(chunk)
                    ahead = sent / HEADER_RATE - (loop.time() - start)
                    if await _until_closed(reader, max(0.001, ahead)):
                        break
        except OSError:
            pass
        finally:
            writer.close()
            stats.down()
        if kind == "huge_header":            # reconnect within the rate
            await asyncio.sleep(max(0.0, sent / HEADER_RATE - (loop.time() - start)))


def attack(kind: str, port: int, sockets: int, stop: threading.Event, stats: Stats) -> None:
    """Run the attack in this thread until `stop` is set."""
    async def main() -> None:
        done = asyncio.Event()
        n = 8 if kind == "huge_header" else sockets
        tasks = []
        for i in range(n):
            tasks.append(asyncio.create_task(attacker(kind, SOURCES[i % len(SOURCES)], port,
                                                      done, stats)))
            if i % 50 == 49:
                await asyncio.sleep(0.02)
        while not stop.is_set():
            await asyncio.sleep(0.1)
        done.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    asyncio.run(main())


def robot(url: str, body: bytes, seconds: float, out: dict) -> None:
    lat, statuses, errors = [], Counter(), Counter()
    end = time.monotonic() + seconds
    with httpx.Client(base_url=url, timeout=10) as client:
        while time.monotonic() < end:
            t = time.perf_counter()
            try:
                r = client.post("/act", content=body, headers={"content-type": "application/json"})
                statuses[r.status_code] += 1
                if r.status_code == 200:
                    lat.append((time.perf_counter() - t) * 1e3)
            except httpx.HTTPError as e:
                errors[type(e).__name__] += 1
            time.sleep(0.05)
    out.update(requests=sum(statuses.values()) + sum(errors.values()),
               statuses={str(k): v for k, v in statuses.items()}, errors=dict(errors),
               p50_ms=float(np.percentile(lat, 50)) if lat else None,
               p99_ms=float(np.percentile(lat, 99)) if lat else None)


def prober(url: str, seconds: float, rss, out: dict) -> None:
    statuses, errors, rss_max = Counter(), Counter(), rss()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            statuses[httpx.get(f"{url}/healthz", timeout=5).status_code] += 1
        except httpx.HTTPError as e:
            errors[type(e).__name__] += 1
        rss_max = max(rss_max, rss())
        time.sleep(0.5)
    out.update(statuses={str(k): v for k, v in statuses.items()}, errors=dict(errors),
               rss_max_mib=rss_max)


def scenario(kind: str, url: str, body: bytes, seconds: float, sockets: int, rss) -> dict:
    port = int(url.rsplit(":", 1)[1])
    stats, stop = Stats(), threading.Event()
    rss0 = rss()
    hold = None
    if kind != "baseline":
        hold = threading.Thread(target=attack, args=(kind, port, sockets, stop, stats))
        hold.start()
        time.sleep(RAMP_S)
    good, probes = {}, {}
    threads = [threading.Thread(target=robot, args=(url, body, seconds, good)),
               threading.Thread(target=prober, args=(url, seconds, rss, probes))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    if hold is not None:
        hold.join(60)
    time.sleep(1.0)
    return {"robot": good, "healthz": probes, "rss_mib": {"start": rss0,
                                                            "max": probes["rss_max_mib"]},
            "attack": {"opened": stats.opened, "closed_by_server": stats.closed,
                       "connect_failed": stats.failed, "held_max": stats.held_max}}


NGINX_CONF = """
worker_processes 1;
pid {dir}/nginx.pid;
error_log {dir}/error.log warn;
events {{ worker_connections 8192; }}
http {{
  access_log off;
  client_header_timeout 10s;
  client_body_timeout 10s;
  keepalive_timeout 5s;
  client_header_buffer_size 1k;
  large_client_header_buffers 4 8k;
  client_max_body_size 1m;
  limit_conn_zone $binary_remote_addr zone=perip:10m;
  upstream ragdp {{ server 127.0.0.1:{upstream}; keepalive 32; }}
  server {{
    listen 127.0.0.1:{port};
    limit_conn perip 128;
    location / {{
      proxy_pass http://ragdp;
      proxy_http_version 1.1;
      proxy_set_header Connection "";
    }}
  }}
  client_body_temp_path {dir}/body;
  proxy_temp_path {dir}/proxy;
}}
"""


class Nginx:
    """nginx in front of `upstream` (the connection limits a deployment would set)."""

    def __init__(self, upstream: int):
        self.dir = Path(tempfile.mkdtemp(prefix="ragdp-nginx-"))
        self.port = free_port()
        conf = self.dir / "nginx.conf"
        conf.write_text(NGINX_CONF.format(dir=self.dir, upstream=upstream, port=self.port))
        self.proc = subprocess.Popen(["nginx", "-c", str(conf), "-g", "daemon off;"])
        for _ in range(100):
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200:
                    return
            time.sleep(0.1)
        raise RuntimeError("nginx did not start")

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)
        shutil.rmtree(self.dir, ignore_errors=True)


def _raise_nofile() -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 65536), hard))


@cli("python -m bench.slowloris")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.slowloris", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", required=True, metavar="LABEL=DIR",
                    help="a source tree to run `python -m service` from (repeat)")
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--sockets", type=int, default=1030)
    ap.add_argument("--scenario", action="append", choices=SCENARIOS,
                    help="scenarios to run (default: all)")
    ap.add_argument("--front", choices=("nginx",), help="also measure each server behind it")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--out", type=Path, default=Path("bench/results/slowloris.json"))
    args = ap.parse_args(argv)
    _raise_nofile()
    _, served, _, body, _ = default_request(args.bundle)
    bundle = str(Path(args.bundle).resolve())
    result: dict = {"machine": machine(), "bundle": args.bundle, "policy": served,
                    "seconds": args.seconds, "sockets": args.sockets, "ramp_s": RAMP_S,
                    "sources": len(SOURCES), "runs": {}}
    for spec in args.tree:
        label, _, tree = spec.partition("=")
        fronts = [None] + ([args.front] if args.front else [])
        for front in fronts:
            name = label if front is None else f"{label}+{front}"
            proc = Process(["service", "--bundle", bundle], {
                "RAGDP_BACKEND": args.backend, "RAGDP_TORCH_THREADS": "1"},
                tree=Path(tree).resolve())
            nginx = Nginx(proc.http) if front == "nginx" else None
            url = nginx.url if nginx else proc.url
            runs = {}
            try:
                for kind in args.scenario or SCENARIOS:
                    r = runs[kind] = scenario(kind, url, body, args.seconds, args.sockets,
                                              proc.rss_mib)
                    base = runs.get("baseline", {}).get("robot", {}).get("p99_ms")
                    if base and r["robot"]["p99_ms"]:
                        r["robot"]["p99_over_baseline"] = r["robot"]["p99_ms"] / base
                    g, h = r["robot"], r["healthz"]
                    print(f"{name:14s} {kind:13s} robot {g['statuses']} err {g['errors']} "
                          f"p50 {g['p50_ms'] or float('nan'):7.1f} p99 "
                          f"{g['p99_ms'] or float('nan'):8.1f} ms | healthz {h['statuses']} "
                          f"err {h['errors']} | rss {r['rss_mib']['start']:.0f}->"
                          f"{r['rss_mib']['max']:.0f} MiB | attack held max "
                          f"{r['attack']['held_max']} closed {r['attack']['closed_by_server']}",
                          flush=True)
            finally:
                if nginx:
                    nginx.close()
                proc.close()
            result["runs"][name] = runs
    write_json(args.out, result)


if __name__ == "__main__":
    main()
