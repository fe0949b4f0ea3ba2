"""The robot-side client: `pip install '.[robot]'` in a fresh venv brings numpy, httpx, grpcio
and protobuf only, and `RemotePolicy` there acts over both transports; its retry budget
outlasts a server restart; a request the server rejects is not retried."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from test_client import ServerProcess
from test_service_support import flat, running, windows

from ragdp_client import RemotePolicy, RequestRejected, RetryPolicy

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {"numpy", "httpx", "grpcio", "protobuf", "ragdp",
           # what those four pull in themselves
           "anyio", "certifi", "h11", "httpcore", "idna", "sniffio", "typing-extensions",
           "typing_extensions", "exceptiongroup", "pip", "setuptools"}

ROBOT_SCRIPT = """
import json, sys
import numpy as np
from ragdp_client import RemotePolicy
obs = np.asarray(json.loads(sys.argv[3]), dtype=np.float32)
out = {}
for url in (sys.argv[1], sys.argv[2]):
    with RemotePolicy(url, task="square_ph", policy="square_ph-edm", sampler="ragdp-ve",
                      leap_ratio=0.75) as p:
        r = p.request(obs, seed=11)
        out[url.split(":")[0]] = {"actions": r.actions.tolist(), "nfe": r.nfe,
                                  "dtype": str(r.actions.dtype)}
heavy = [m for m in ("torch", "pydantic", "fastapi", "faiss", "h5py") if m in sys.modules]
out["heavy"] = heavy
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def robot_venv(tmp_path_factory) -> Path:
    venv = tmp_path_factory.mktemp("robot") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    subprocess.run([str(venv / "bin" / "pip"), "install", "-q", f"{ROOT}[robot]"], check=True,
                   timeout=900, capture_output=True)
    return venv


@pytest.mark.slow
def test_robot_extra_installs_only_the_small_client(robot_venv):
    listed = subprocess.run([str(robot_venv / "bin" / "pip"), "list", "--format", "json"],
                            check=True, capture_output=True, text=True).stdout
    names = {p["name"].lower() for p in json.loads(listed)}
    assert {"numpy", "httpx", "grpcio", "protobuf"} <= names
    assert names <= {n.lower() for n in ALLOWED}, names - {n.lower() for n in ALLOWED}


def test_remote_policy_in_the_robot_venv_acts_over_both_transports(robot_venv, tiny_bundle,
                                                                    square_demos):
    window = flat(windows(square_demos, 1)[0])
    with running(tiny_bundle) as srv:
        r = subprocess.run([str(robot_venv / "bin" / "python"), "-c", ROBOT_SCRIPT,
                            srv.http_url, f"grpc://{srv.grpc_target}",
                            json.dumps(window.tolist())],
                           cwd="/", capture_output=True, text=True, timeout=120,
                           env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        direct = httpx.post(f"{srv.http_url}/act", json={
            "policy": "square_ph-edm", "sampler": "ragdp-ve", "leap_ratio": 0.75, "seed": 11,
            "observation": window.tolist()}).json()
    assert out["heavy"] == []
    assert out["http"] == out["grpc"]
    assert out["http"]["dtype"] == "float32" and out["http"]["nfe"] == 10
    np.testing.assert_array_equal(np.float32(out["http"]["actions"]),
                                  np.float32(direct["actions"]))


def test_the_retry_budget_outlasts_a_server_restart(tiny_bundle, square_demos):
    window = flat(windows(square_demos, 1)[0])
    srv = ServerProcess(tiny_bundle)
    policies = [RemotePolicy(url, policy="square_ph-edm", sampler="dpmpp", num_steps=2,
                             retry=RetryPolicy(budget_s=60)) for url in (srv.http, srv.grpc)]
    answers, errors = [], []

    def keep_calling(p: RemotePolicy, stop: threading.Event):
        while not stop.is_set():
            try:
                answers.append(p.act(window, seed=1))
            except Exception as e:  # noqa: BLE001 - recorded: the test asserts there are none
                errors.append(e)
            time.sleep(0.05)

    stop = threading.Event()
    threads = [threading.Thread(target=keep_calling, args=(p, stop)) for p in policies]
    for t in threads:
        t.start()
    try:
        deadline = time.time() + 60                   # every client answered before the crash
        while len(answers) < 3 * len(policies) and time.time() < deadline:
            time.sleep(0.05)
        srv.kill()                                    # a crash, then a restart on the same ports
        srv = ServerProcess(tiny_bundle, srv.http_port, srv.grpc_port)
        n = len(answers)
        deadline = time.time() + 60
        while len(answers) < n + 10 and time.time() < deadline:
            time.sleep(0.1)
    finally:
        stop.set()
        for t in threads:
            t.join(120)
        srv.kill()
        for p in policies:
            p.close()
    assert errors == []
    assert len(answers) >= n + 10
    # same seed, same actions (to the last bits a batch of two rows can change)
    assert all(np.allclose(a, answers[0], atol=1e-5) for a in answers)


def test_a_rejected_request_is_not_retried(tiny_bundle):
    with running(tiny_bundle) as srv:
        for url in (srv.http_url, f"grpc://{srv.grpc_target}"):
            with RemotePolicy(url, policy="square_ph-edm",
                              retry=RetryPolicy(budget_s=30)) as p:
                t = time.monotonic()
                with pytest.raises(RequestRejected, match="2 steps x 23 values"):
                    p.act(np.zeros((1, 23), np.float32))
                assert time.monotonic() - t < 2
