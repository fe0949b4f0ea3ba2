"""`python -m service` supervised (service/supervisor.py), as a process on loopback: a killed
serving process is replaced by a fork of the supervisor and answers the same; a killed
supervisor takes its serving process with it; a knowledge base grown on disk is what the next
serving process serves; the exit statuses of the serving process are the supervisor's."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import grpc
import h5py
import httpx
import numpy as np
import pytest
from test_service_support import KEYS, free_port

from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.v1 import policy_pb2_grpc as pb_grpc

ROOT = Path(__file__).resolve().parents[1]
ADMIN = "admin-secret"
BODY = {"policy": "square_ph-edm", "observation": [[0.1] * 23] * 2, "seed": 5,
        "sampler": "ragdp-sde", "num_steps": 2}

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="the supervisor forks (Linux)")


class Served:
    """`python -m service` with its output in a file; ports from its log when asked for 0."""

    def __init__(self, bundle: Path, log: Path, http: int = 0, grpc_port: int = 0, **env):
        self.log = log
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service", "--bundle", str(bundle)], cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT), "RAGDP_HTTP_PORT": str(http),
                 "RAGDP_GRPC_PORT": str(grpc_port), "RAGDP_LOG_LEVEL": "info",
                 "RAGDP_MAX_WAIT_MS": "0", **env},
            stdout=log.open("w"), stderr=subprocess.STDOUT)

    def text(self) -> str:
        return self.log.read_text()

    def wait_for(self, pattern: str, count: int = 1, timeout: float = 120) -> list[str]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = re.findall(pattern, self.text())
            if len(found) >= count:
                return found
            assert self.proc.poll() is None, self.text()[-3000:]
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} in the log:\n{self.text()[-3000:]}")

    def ports(self, count: int = 1) -> tuple[int, int]:
        http, grpc_port = self.wait_for(r"HTTP on 127\.0\.0\.1:(\d+), gRPC on 127\.0\.0\.1:(\d+)",
                                        count)[count - 1]
        return int(http), int(grpc_port)

    def serving_process(self) -> int:
        pid = self.proc.pid
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        assert len(kids) == 1, kids
        return int(kids[0])

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(60)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()


def wait_ready(url: str, timeout: float = 120) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if httpx.get(f"{url}/readyz", timeout=5).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise AssertionError("not ready")


def act(url: str, body: dict = BODY) -> dict:
    r = httpx.post(f"{url}/act", json=body, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def grpc_actions(target: str) -> list[float]:
    with grpc.insecure_channel(target) as ch:
        req = pb.ActRequest(policy=BODY["policy"], seed=BODY["seed"], sampler=BODY["sampler"],
                            num_steps=BODY["num_steps"])
        req.flat.shape.extend([2, 23])
        req.flat.data.extend([0.1] * 46)
        r = pb_grpc.PolicyServiceStub(ch).Act(req, timeout=30)
        return list(r.actions.data)


def gone(pid: int, timeout: float = 10) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return True
        if state in "ZX":
            return True
        time.sleep(0.02)
    return False


def test_a_killed_serving_process_is_replaced_and_answers_the_same(tiny_bundle, tmp_path):
    srv = Served(tiny_bundle, tmp_path / "server.log")        # ports 0: chosen once, kept
    try:
        http, grpc_port = srv.ports()
        url, target = f"http://127.0.0.1:{http}", f"127.0.0.1:{grpc_port}"
        wait_ready(url)
        before, before_grpc = act(url), grpc_actions(target)
        srv.wait_for("bundles loaded in .* for the next serving processes")
        first = srv.serving_process()
        for round_ in (2, 3):
            killed = srv.serving_process()
            os.kill(killed, signal.SIGKILL)
            # polls sent meanwhile wait in the supervisor's socket (not refused) until the
            # next serving process takes them
            wait_ready(url)
            assert srv.ports(round_) == (http, grpc_port)
            assert act(url)["actions"] == before["actions"]
            assert grpc_actions(target) == before_grpc
            assert srv.proc.poll() is None and srv.serving_process() not in (first, killed)
        assert srv.text().count("policies loaded before the fork") == 2
        assert "killed by SIGKILL" in srv.text()
        # the supervisor itself runs no thread of its own that a fork could inherit
        assert len(os.listdir(f"/proc/{srv.proc.pid}/task")) == 1
        last = srv.serving_process()
        assert srv.stop() == 0
        assert gone(last)
    finally:
        srv.stop()


def test_a_killed_supervisor_takes_its_serving_process_with_it(tiny_bundle, tmp_path):
    http, grpc_port = free_port(), free_port()
    srv = Served(tiny_bundle, tmp_path / "a.log", http, grpc_port)
    try:
        wait_ready(f"http://127.0.0.1:{http}")
        child = srv.serving_process()
        srv.proc.kill()
        srv.proc.wait()
        assert gone(child)
        # the ports are free again: the orchestrator's restart binds them
        again = Served(tiny_bundle, tmp_path / "b.log", http, grpc_port)
        try:
            wait_ready(f"http://127.0.0.1:{http}")
            assert grpc_actions(f"127.0.0.1:{grpc_port}")
            assert again.stop() == 0
        finally:
            again.stop()
    finally:
        srv.stop()


def test_a_knowledge_base_grown_on_disk_is_what_the_next_serving_process_serves(
        tiny_bundle, square_demos, tmp_path):
    bundle = tmp_path / "square_ph"
    shutil.copytree(tiny_bundle, bundle)
    with h5py.File(square_demos, "r") as f:
        g = f["data/demo_1"]
        obs = {k: np.asarray(g["obs"][k], np.float32) for k in KEYS}
        actions = np.asarray(g["actions"], np.float32)
    obs["object"][:, :3] += 0.05
    demo = {"name": "robot-7:episode-31", "observation": {k: v.tolist() for k, v in obs.items()},
            "actions": actions.tolist()}
    window = np.concatenate([obs[k][10:12] for k in KEYS], axis=1).tolist()
    srv = Served(bundle, tmp_path / "server.log", RAGDP_ADMIN_KEY=ADMIN)
    try:
        http, _ = srv.ports()
        url = f"http://127.0.0.1:{http}"
        wait_ready(url)
        srv.wait_for("bundles loaded in .* for the next serving processes")
        r = httpx.post(f"{url}/v1/admin/knowledge-base", json={"demonstrations": [demo]},
                       headers={"x-admin-key": ADMIN}, timeout=300)
        assert r.status_code == 200, r.text
        grown = r.json()["fingerprints"]
        os.kill(srv.serving_process(), signal.SIGKILL)
        srv.ports(2)
        wait_ready(url)
        for restart in (2, 3):
            listing = httpx.get(f"{url}/v1/policies").json()["policies"]
            assert {p["name"]: p["fingerprint"] for p in listing} == grown
            assert act(url, {**BODY, "observation": window})["retrieval"]["demo"] == \
                demo["name"]
            # the first restart read the grown bundle from disk; the supervisor loaded it again
            # once that serving process was ready, and the next one started from its copy
            assert srv.text().count("policies loaded before the fork") == restart - 2
            if restart == 2:
                srv.wait_for("bundles loaded in .* for the next serving processes", 2)
                os.kill(srv.serving_process(), signal.SIGKILL)
                srv.ports(3)
                wait_ready(url)
        assert srv.stop() == 0
    finally:
        srv.stop()


FAKE = """
import asyncio, os, signal, sys
from service import supervisor
from service.config import Settings
supervisor.BACKOFF_S = 0.01
async def serve(settings, http_socket, loader, on_ready):
    print("serving", os.getpid(), flush=True)
    if sys.argv[1] == "crash":
        os.kill(os.getpid(), signal.SIGKILL)
    return int(sys.argv[1])
sys.exit(supervisor.supervise(Settings(http_port=0, grpc_port=0), serve))
"""


@pytest.mark.parametrize("how, status, forks", [("crash", 1, 5), ("2", 2, 1), ("1", 1, 1),
                                                 ("0", 0, 1)])
def test_serving_process_statuses_end_or_restart_the_supervisor(how, status, forks):
    """Dying before ready (a crash): retried with a back-off, then status 1; a status of its
    own (0 stopped, 1 loading failed, 2 bad settings or bundle): the supervisor's, no retry."""
    p = subprocess.run([sys.executable, "-c", FAKE, how], cwd=ROOT, capture_output=True,
                       text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert p.returncode == status, p.stderr[-3000:]
    assert p.stdout.count("serving") == forks, p.stdout
    if how == "crash":
        assert "died before they were ready" in p.stderr


def test_unsupervised_serves_in_one_process(tiny_bundle, tmp_path):
    http, grpc_port = free_port(), free_port()
    srv = Served(tiny_bundle, tmp_path / "server.log", http, grpc_port, RAGDP_SUPERVISE="0")
    try:
        wait_ready(f"http://127.0.0.1:{http}")
        assert not Path(f"/proc/{srv.proc.pid}/task/{srv.proc.pid}/children").read_text().split()
        assert act(f"http://127.0.0.1:{http}")["actions"]
        assert "supervisor" not in srv.text()
        assert srv.stop() == 0
    finally:
        srv.stop()
