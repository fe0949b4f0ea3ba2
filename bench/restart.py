"""kill -9 -> ready under load: how long a robot's server is gone after a crash, against the
robot client's retry budget (`ragdp_client.RetryPolicy`, issue 26).

    python -m bench.restart [--bundle models/square_ph] [--rounds 3] [--clients 8] \
        [--out bench/results/restart.json]

A server (`python -m service`, the bundle's default backend choice, its cache warm from a first
start) serves `--clients` closed-loop HTTP clients; each round kills it with SIGKILL, starts it
again at once on the same ports, and measures from the kill to the first /readyz 200 and to the
first /act 200 of the clients (which keep sending, getting refused connections and 503s
meanwhile), and the server's own log of its start-up (loading, backend, warm-up). The budget
check: the client's default budget over the worst kill -> first answer.
"""

from __future__ import annotations

import argparse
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


def start(bundle: str, http: int, grpc: int, log: Path, backend: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAGDP_HTTP_PORT": str(http),
           "RAGDP_GRPC_PORT": str(grpc), "RAGDP_LOG_LEVEL": "info", "RAGDP_BACKEND": backend,
           "RAGDP_TORCH_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "service", "--bundle", bundle], cwd=ROOT,
                            env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)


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
    """Closed-loop clients in threads; `first_ok_after(t)`: the first 200 that ended after t."""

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
                    r = cl.post("/act", content=self.body,
                                headers={"content-type": "application/json"})
                    if r.status_code == 200:
                        self.oks.append(time.perf_counter())
                    else:
                        time.sleep(0.05)
                except httpx.HTTPError:
                    time.sleep(0.05)

    def first_ok_after(self, t: float, timeout_s: float = 120) -> float:
        end = time.perf_counter() + timeout_s
        while time.perf_counter() < end:
            later = [x for x in self.oks[-64:] if x > t]
            if later:
                return min(later)
            time.sleep(0.01)
        raise RuntimeError("no /act answer after the restart")

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(15)


STAGES = re.compile(r"(loaded .* in [\d.]+ s|warm-up .*|backend .*|ready: .*)")


@cli("python -m bench.restart")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.restart", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--out", type=Path, default=Path("bench/results/restart.json"))
    args = ap.parse_args(argv)
    _, served, _, body, _ = default_request(args.bundle)
    bundle = str(Path(args.bundle).resolve())
    http, grpc = free_port(), free_port()
    url = f"http://127.0.0.1:{http}"
    logs = Path(tempfile.mkdtemp(prefix="ragdp-restart-"))
    t0 = time.perf_counter()
    proc = start(bundle, http, grpc, logs / "first.log", args.backend)
    first = wait_ready(url) - t0
    print(f"first start (cache warm or filled now): ready in {first:.1f} s", flush=True)
    load = Load(url, body, args.clients)
    rounds = []
    try:
        for i in range(args.rounds):
            time.sleep(3.0)                    # serving under load
            killed = time.perf_counter()
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            proc = start(bundle, http, grpc, logs / f"round{i}.log", args.backend)
            spawned = time.perf_counter()          # answers of the killed process end before
            ready = wait_ready(url) - killed
            answered = load.first_ok_after(spawned) - killed
            stages = STAGES.findall((logs / f"round{i}.log").read_text())
            rounds.append({"kill_to_ready_s": ready, "kill_to_first_act_s": answered,
                           "log": stages})
            print(f"round {i}: kill -> ready {ready:.2f} s, -> first /act 200 {answered:.2f} s",
                  flush=True)
    finally:
        load.stop()
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    worst = max(r["kill_to_first_act_s"] for r in rounds)
    budget = RetryPolicy().budget_s
    result = {"machine": machine(), "bundle": args.bundle, "policy": served,
              "clients": args.clients, "backend": args.backend, "first_start_s": first,
              "rounds": rounds, "worst_kill_to_first_act_s": worst,
              "client_budget_s": budget, "budget_over_worst": budget / worst}
    print(f"worst kill -> first answer {worst:.2f} s; the client's default budget {budget:.0f} s"
          f" ({budget / worst:.1f}x)")
    write_json(args.out, result)


if __name__ == "__main__":
    main()
