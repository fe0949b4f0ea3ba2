"""`python -m service.ray` on a local Ray cluster (started by the command, 2 CPUs): a
2-replica Serve deployment answers /act, gRPC Act and StreamAct, the listing, health,
metrics and errors like `python -m service` for the same seeds; a replica killed mid-traffic
costs at most retryable errors (never a wrong answer) and is replaced; SIGTERM removes the
deployment and exits 0. Skipped when Ray Serve is not installed."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from test_client import ServerProcess
from test_service_support import free_port, stub, until

from bench.clients import serving
from ragdp_client import GrpcTransport, HttpTransport, RetryPolicy
from ragdp_wire import contract as c
from ragdp_wire.v1 import policy_pb2 as pb

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "models" / "square_ph"
# slow: the module's Ray cluster and deployment take ~50 s to start here
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                 reason="Ray is not installed (pip install './[ray]')")]
REPLICA = "ray::ServeReplica:ragdp:PolicyReplica"


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            tree.setdefault(ppid, []).append(int(d))
    return tree


def replica_pids(root: int) -> list[int]:
    """The policy replicas' processes among `root`'s descendants (the local cluster's)."""
    tree, out, todo = _children(), [], [root]
    while todo:
        for child in tree.get(todo.pop(), []):
            todo.append(child)
            try:
                cmd = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            if cmd.decode(errors="replace").startswith(REPLICA):
                out.append(child)
    return sorted(out)


ADMIN_KEY = "ray-admin"


class RayDeployment:
    def __init__(self, log: Path, replicas: int = 2):
        self.http_port, self.grpc_port = free_port(), free_port()
        self.log = open(log, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.ray", "--bundle", str(BUNDLE), "--replicas",
             str(replicas), "--replica-cpus", "0.5", "--num-cpus", "2", "--address", "local",
             "--http-port", str(self.http_port), "--grpc-port", str(self.grpc_port),
             "--log-level", "warning"], cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT,
            env={**os.environ, "RAY_DEDUP_LOGS": "0", "RAGDP_ADMIN_KEY": ADMIN_KEY})
        self.wait_ready(240)

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def ready(self) -> bool:
        """/readyz 200 and gRPC health SERVING."""
        return serving(self.http, self.grpc_target)

    def wait_ready(self, timeout: float) -> None:
        deadline = time.time() + timeout
        while time.time() < deadline:
            assert self.proc.poll() is None, f"service.ray exited: {self.proc.returncode}"
            if self.ready() and len(replica_pids(self.proc.pid)) >= 2:
                return
            time.sleep(0.5)
        raise TimeoutError("the Ray deployment did not become ready")

    def stop(self, timeout: float = 90) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def plain():
    s = ServerProcess(BUNDLE)
    yield s
    s.kill()


@pytest.fixture(scope="module")
def ray_dep(tmp_path_factory):
    d = RayDeployment(tmp_path_factory.mktemp("ray") / "service_ray.log")
    yield d
    d.stop()


def windows(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lo = np.array([-0.2, -0.2, 0.8, *[-1] * 11, -0.3, -0.3, 0.8, -1, -1, -1, -1, 0, -0.05])
    hi = np.array([0.2, 0.2, 0.9, *[1] * 11, 0.3, 0.3, 1.2, 1, 1, 1, 1, 0.05, 0])
    return [rng.uniform(lo, hi, (2, 23)).astype(np.float32) for _ in range(n)]


REQUESTS = [dict(), dict(policy="square_ph-edm", sampler="dpmpp", num_steps=4),
            dict(policy="square_ph-ddpm", sampler="ragdp-vp", leap_ratio=0.9, return_chunk=True)]


def answers(http: str, target: str) -> list[tuple[c.ActResponse, c.ActResponse]]:
    h, g = HttpTransport(http), GrpcTransport(target)
    try:
        return [(h.act(c.ActRequest(observation=o, seed=s, **kw)),
                 g.act(c.ActRequest(observation=o, seed=s, **kw)))
                for s, o in enumerate(windows(3)) for kw in REQUESTS]
    finally:
        h.close()
        g.close()


def same(a: c.ActResponse, b: c.ActResponse) -> None:
    """Equal but for what differs between any two calls; actions bit for bit (one request at
    a time: no batching)."""
    for f in dataclasses.fields(c.ActResponse):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in ("timing_ms", "request_id"):
            continue
        if f.name in ("actions", "chunk") and x is not None:
            assert x.dtype == y.dtype == np.float32 and x.tobytes() == y.tobytes(), \
                (f.name, float(np.abs(x - y).max()))
        else:
            assert x == y, f.name


def test_python_m_service_needs_no_ray():
    r = subprocess.run([sys.executable, "-c", "import sys, service.__main__, service.server, "
                        "client.rollout; assert 'ray' not in sys.modules"], cwd=ROOT)
    assert r.returncode == 0


def test_act_grpc_and_listing_answer_like_the_plain_server(plain, ray_dep):
    expected = answers(plain.http, f"127.0.0.1:{plain.grpc_port}")
    got = answers(ray_dep.http, ray_dep.grpc_target)
    for (eh, eg), (gh, gg) in zip(expected, got):
        same(gh, eh)
        same(gg, eg)
        same(gg, gh)
    assert HttpTransport(ray_dep.http).policies() == HttpTransport(plain.http).policies()
    assert GrpcTransport(ray_dep.grpc_target).policies() == HttpTransport(plain.http).policies()
    # a StreamAct session through the front: seeds s, s+1, ... as on the plain server
    obs = windows(3)

    def stream(target: str) -> list[np.ndarray]:
        channel, s = stub(target)
        msgs = [pb.ActRequest(policy="square_ph-edm", seed=11 if i == 0 else None,
                              flat=pb.Tensor(shape=o.shape, data=o.ravel()))
                for i, o in enumerate(obs)]
        out = [np.array(r.actions.data) for r in s.StreamAct(iter(msgs), timeout=30)]
        channel.close()
        return out
    got, expected = stream(ray_dep.grpc_target), stream(f"127.0.0.1:{plain.grpc_port}")
    assert len(got) == len(expected) == 3
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)


def test_health_metrics_and_errors_are_the_plain_servers(plain, ray_dep):
    for url in (plain.http, ray_dep.http):
        assert httpx.get(f"{url}/healthz").json()["status"] == "alive"
        assert httpx.get(f"{url}/readyz").json()["status"] == "ready"
        m = httpx.get(f"{url}/metrics")
        assert m.status_code == 200 and "ragdp_requests_total" in m.text
    for path, kw, status, code in (("/act", dict(content=b"{"), 400, "malformed_json"),
                                   ("/act", dict(json={"observation": [[0.0]]}), 422,
                                    "invalid_argument"),
                                   ("/nope", dict(json={}), 404, "not_found")):
        a = httpx.post(f"{ray_dep.http}{path}", headers={"x-request-id": "probe-1"}, **kw)
        b = httpx.post(f"{plain.http}{path}", headers={"x-request-id": "probe-1"}, **kw)
        assert (a.status_code, a.json()) == (b.status_code, b.json()) == \
            (status, {**b.json(), "code": code, "request_id": "probe-1"})
        assert a.headers.get_list("x-request-id") == ["probe-1"]
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    channel = grpc.insecure_channel(ray_dep.grpc_target)
    health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""))
    assert health.status == health_pb2.HealthCheckResponse.SERVING
    _, s = stub(ray_dep.grpc_target)
    with pytest.raises(grpc.RpcError) as e:
        s.Act(pb.ActRequest(policy="nope", flat=pb.Tensor(shape=[2, 23], data=[0.0] * 46)),
              timeout=10)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(e.value.trailing_metadata())["ragdp-code"] == "invalid_argument"
    channel.close()


def test_admin_calls_are_refused_with_the_offline_recipe(ray_dep):
    # each replica holds its own index, and a call reaches one of them
    r = httpx.post(f"{ray_dep.http}/v1/admin/knowledge-base", headers={"x-admin-key": ADMIN_KEY},
                   json={"demonstrations": [{"name": "x", "observation": {}, "actions": []}]})
    assert r.status_code == 409 and r.json()["code"] == "conflict"
    assert "ragdp.kb build --extend" in r.json()["detail"]


@pytest.mark.slow
def test_a_killed_replica_costs_only_retryable_errors_and_is_replaced(ray_dep):
    before = replica_pids(ray_dep.proc.pid)
    assert len(before) == 2
    obs = windows(1)[0]
    ref = HttpTransport(ray_dep.http).act(c.ActRequest(observation=obs, seed=5)).actions
    stop_at = time.time() + 8
    raw: Counter = Counter()
    wrong: list[str] = []
    retried: list[int] = []

    def raw_http():          # no retries: what a client sees
        with httpx.Client(timeout=30) as cl:
            while time.time() < stop_at:
                r = cl.post(f"{ray_dep.http}/act", json={"seed": 5, "observation": obs.tolist()})
                raw[(r.status_code, r.json().get("code") if r.status_code != 200 else "ok")] += 1
                if r.status_code == 200 and not np.allclose(r.json()["actions"], ref,
                                                             atol=1e-5):
                    wrong.append("http")

    def raw_grpc():
        channel, s = stub(ray_dep.grpc_target)
        msg = pb.ActRequest(seed=5, flat=pb.Tensor(shape=obs.shape, data=obs.ravel()))
        while time.time() < stop_at:
            try:
                r = s.Act(msg, timeout=30)
                raw[("grpc", "ok")] += 1
                if not np.allclose(np.array(r.actions.data).reshape(ref.shape), ref, atol=1e-5):
                    wrong.append("grpc")
            except grpc.RpcError as e:
                md = dict(e.trailing_metadata() or ())
                raw[("grpc", e.code().name, md.get("ragdp-code"))] += 1
        channel.close()

    def robot(transport):    # ragdp_client: retries retryable codes within its budget
        while time.time() < stop_at:
            r = transport.act(c.ActRequest(observation=obs, seed=5))
            retried.append(1)
            if not np.allclose(r.actions, ref, atol=1e-5):
                wrong.append("robot")

    retry = RetryPolicy(budget_s=60)
    threads = [threading.Thread(target=f, args=a) for f, a in (
        (raw_http, ()), (raw_grpc, ()), (robot, (HttpTransport(ray_dep.http, retry=retry),)),
        (robot, (GrpcTransport(ray_dep.grpc_target, retry=retry),)))]
    for t in threads:
        t.start()
    until(lambda: raw[(200, "ok")] > 0 and raw[("grpc", "ok")] > 0 and retried,
          what="every client to be served before a replica is killed")
    os.kill(before[0], signal.SIGKILL)
    for t in threads:
        t.join(120)
    assert not wrong
    allowed = {(200, "ok"), (503, "unavailable"), ("grpc", "ok"),
               ("grpc", "UNAVAILABLE", "unavailable")}
    assert set(raw) <= allowed, raw
    assert raw[(200, "ok")] > 0 and raw[("grpc", "ok")] > 0 and len(retried) > 0
    ray_dep.wait_ready(180)                       # replaced, loaded and warmed up
    after = replica_pids(ray_dep.proc.pid)
    assert len(after) == 2 and before[0] not in after and before[1] in after


def test_sigterm_removes_the_deployment_and_exits_0(ray_dep):
    assert ray_dep.stop() == 0
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{ray_dep.http}/healthz", timeout=2)
