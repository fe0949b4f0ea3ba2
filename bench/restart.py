"""kill -9 -> ready under load: how long a robot's server is gone after a crash, against the
robot client's retry budget (`ragdp_client.RetryPolicy`, issue 26).

    python -m bench.restart [--bundle models/square_ph] [--modes child,parent,single] \
        [--rounds 3] [--clients 8] [--imports 3] [--http-port 0 --grpc-port 0] \
        [--out bench/results/restart.json]

A server (`python -m service`, the bundle's default backend choice, its cache warm from a first
start) serves `--clients` closed-loop HTTP clients; each round kills a process with SIGKILL and
measures from the kill to the first /readyz 200 and to the first /act 200 that the clients
(which keep sending, getting refused or waiting connections and 503s meanwhile) get to a request
sent once the killed process is dead, and the server's own log of its start-up (loading,
backend, warm-up). Modes (one server each, in the order given):

- `child`: the supervised server (service/supervisor.py); the serving process is killed and its
  supervisor forks another (what the supervisor restores);
- `parent`: the supervised server; the supervisor is killed (its serving process dies with it)
  and `python -m service` is started again at once on the same ports (what an orchestrator
  restores: a cold start);
- `single`: `RAGDP_SUPERVISE=0`, one process, killed and started again (before the supervisor).

Each mode also times `import torch` and `import service.__main__` in fresh interpreters under
the same load, its engines built (the floor of a cold start). The budget check: the client's
default budget over the worst kill -> first answer, per mode and over the supervised modes.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

from bench.clients import free_port
from bench.common import machine, write_json
from bench.serving import default_request
from ragdp.errors import cli
from ragdp_client import RetryPolicy

ROOT = Path(__file__).resolve().parents[1]


MODES = ("child", "parent", "single")


def start(bundle: str, http: int, grpc: int, log: Path, backend: str,
          supervise: bool) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAGDP_HTTP_PORT": str(http),
           "RAGDP_GRPC_PORT": str(grpc), "RAGDP_LOG_LEVEL": "info", "RAGDP_BACKEND": backend,
           "RAGDP_TORCH_THREADS": "1", "RAGDP_SUPERVISE": "1" if supervise else "0"}
    return subprocess.Popen([sys.executable, "-m", "service", "--bundle", bundle], cwd=ROOT,
                            env=env, stdout=log.open("a"), stderr=subprocess.STDOUT)


def serving_process(supervisor: int, timeout_s: float = 60) -> int:
    """The pid of the supervisor's serving process."""
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end:
        kids = Path(f"/proc/{supervisor}/task/{supervisor}/children").read_text().split()
        if kids:
            return int(kids[0])
        time.sleep(0.01)
    raise RuntimeError("the supervisor has no serving process")


def wait_dead(pid: int) -> None:
    """Until `pid` is gone or a zombie (its answers have ended)."""
    while True:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in "ZX":
                return
        except (FileNotFoundError, IndexError):
            return
        time.sleep(0.002)


def wait_engines(url: str, timeout_s: float = 300) -> None:
    """Until /readyz says the engines are no longer building (fast start builds them behind)."""
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end:
        with contextlib.suppress(httpx.HTTPError, ValueError):
            r = httpx.get(f"{url}/readyz", timeout=2)
            if r.status_code == 200 and r.json().get("engines") != "building":
                return
        time.sleep(0.2)
    raise RuntimeError("the engines were not built")


IMPORTS = {"python": "pass", "torch": "import torch", "service": "import service.__main__"}


def import_time() -> dict[str, float]:
    """Seconds a fresh interpreter takes to start and exit, to import torch, and to import
    service.__main__ (all that a cold start imports), one after the other."""
    out = {}
    for name, code in IMPORTS.items():
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
        out[name] = time.perf_counter() - t
    return out


def wait_ready(url: str, timeout_s: float = 300) -> float:
    t = time.perf_counter()
    while time.perf_counter() - t < timeout_s:
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return time.perf_counter()
        except httpx.HTTPError:
            pass
        time.sleep(0.02)
    raise RuntimeError("the server did not become ready")


class Load:
    """Closed-loop clients in threads; `first_ok_after(t)`: the end of the first 200 to a
    request sent after t (an answer of the killed process can still be read after the kill)."""

    def __init__(self, url: str, body: bytes, clients: int):
        self.url, self.body, self.oks = url, body, []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, daemon=True) for _ in range(clients)]
        for t in self._threads:
            t.start()

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as cl:
            while not self._stop.is_set():
                try:
                    sent = time.perf_counter()
                    r = cl.post("/act", content=self.body,
                                headers={"content-type": "application/json"})
                    if r.status_code == 200:
                        self.oks.append((sent, time.perf_counter()))
                    else:
                        time.sleep(0.05)
                except httpx.HTTPError:
                    time.sleep(0.05)

    def first_ok_after(self, t: float, timeout_s: float = 120) -> float:
        end = time.perf_counter() + timeout_s
        while time.perf_counter() < end:
            later = [end for sent, end in self.oks[-64:] if sent > t]
            if later:
                return min(later)
            time.sleep(0.01)
        raise RuntimeError("no /act answer after the restart")

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(15)


STAGES = re.compile(r"(loaded .* in [\d.]+ s|warm-up .*|backend .*|ready: .*)")


def run_mode(mode: str, args, bundle: str, body: bytes, http: int, grpc: int,
             logs: Path) -> dict:
    url = f"http://127.0.0.1:{http}"
    log = logs / f"{mode}.log"
    t0 = time.perf_counter()
    proc = start(bundle, http, grpc, log, args.backend, mode != "single")
    first = wait_ready(url) - t0
    print(f"{mode}: first start (cache warm or filled now): ready in {first:.1f} s", flush=True)
    load = Load(url, body, args.clients)
    rounds = []
    try:
        wait_engines(url)           # their build is no part of the steady load
        time.sleep(3.0)
        imported = [import_time() for _ in range(args.imports)]
        def times(key: str) -> str:
            return ", ".join(f"{x[key]:.2f}" for x in imported)
        print(f"{mode}: under this load, import torch {times('torch')} s, service.__main__ "
              f"{times('service')} s", flush=True)
        for i in range(args.rounds):
            time.sleep(3.0)                    # serving under load
            seen = log.stat().st_size
            load_avg = os.getloadavg()[0]
            # the process that answers: the serving process of a supervisor, which dies with
            # it (a moment later: the answers it gives until then do not count)
            pid = proc.pid if mode == "single" else serving_process(proc.pid)
            killed = time.perf_counter()
            if mode == "child":
                os.kill(pid, signal.SIGKILL)
            else:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
            wait_dead(pid)
            dead = time.perf_counter()
            if mode != "child":
                proc = start(bundle, http, grpc, log, args.backend, mode != "single")
            ready = wait_ready(url) - killed
            answered = load.first_ok_after(dead) - killed      # to a request sent after
            time.sleep(0.2)
            with log.open() as f:
                f.seek(seen)
                stages = STAGES.findall(f.read())
            rounds.append({"kill_to_ready_s": ready, "kill_to_first_act_s": answered,
                           "load_avg_1m": load_avg, "log": stages})
            print(f"{mode} round {i}: kill -> ready {ready:.2f} s, -> first /act 200 "
                  f"{answered:.2f} s (load average {load_avg:.1f})", flush=True)
    finally:
        load.stop()
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    worst = max(r["kill_to_first_act_s"] for r in rounds)
    return {"first_start_s": first, "import_s": imported, "rounds": rounds,
            "worst_kill_to_first_act_s": worst,
            "client_budget_over_worst": RetryPolicy().budget_s / worst}


@cli("python -m bench.restart")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.restart", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--modes", default=",".join(MODES),
                    help=f"comma-separated, of {', '.join(MODES)} (default: all, in that order)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--imports", type=int, default=3,
                    help="timed imports of service.__main__ per mode (default 3)")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--http-port", type=int, default=0, help="default: a free port")
    ap.add_argument("--grpc-port", type=int, default=0, help="default: a free port")
    ap.add_argument("--out", type=Path, default=Path("bench/results/restart.json"))
    args = ap.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or set(modes) - set(MODES):
        ap.error(f"--modes: choose among {', '.join(MODES)}")
    _, served, _, body, _ = default_request(args.bundle)
    bundle = str(Path(args.bundle).resolve())
    http, grpc = args.http_port or free_port(), args.grpc_port or free_port()
    logs = Path(tempfile.mkdtemp(prefix="ragdp-restart-"))
    results = {m: run_mode(m, args, bundle, body, http, grpc, logs) for m in modes}
    budget = RetryPolicy().budget_s
    supervised = [results[m]["worst_kill_to_first_act_s"] for m in modes if m != "single"]
    worst = max(supervised or [results["single"]["worst_kill_to_first_act_s"]])
    result = {"machine": machine(), "bundle": args.bundle, "policy": served,
              "clients": args.clients, "backend": args.backend, "modes": results,
              "worst_kill_to_first_act_s": worst, "client_budget_s": budget,
              "budget_over_worst": budget / worst}
    for m, r in results.items():
        ready = ", ".join(f"{x['kill_to_ready_s']:.2f}" for x in r["rounds"])
        imports = ", ".join(f"{x['service']:.2f}" for x in r["import_s"])
        print(f"{m}: kill -> ready {ready} s; worst -> first answer "
              f"{r['worst_kill_to_first_act_s']:.2f} s (budget {r['client_budget_over_worst']:.1f}x"
              f"); import {imports} s")
    print(f"worst kill -> first answer {worst:.2f} s; the client's default budget {budget:.0f} s"
          f" ({budget / worst:.1f}x)")
    write_json(args.out, result)


if __name__ == "__main__":
    main()
