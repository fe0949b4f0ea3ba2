"""What a hostile probe found, each fixed and held here: huge inputs, non-finite outputs,
bugs behind the error boundary, clients that go away, slow or idle connections, requests that
cost too much, impossible tensors, and stopping with work queued."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import torch
from test_service_support import flat, free_port, running, running_jobs, until, windows

from ragdp_client import GrpcTransport, RequestRejected, RetryPolicy
from ragdp_wire import contract as c
from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.wire import array_to_tensor
from service.config import BundleRef
from service.registry import load_entries
from service.server import BackgroundServer

ROOT = Path(__file__).resolve().parents[1]
EDM, DDPM = "square_ph-edm", "square_ph-ddpm"
SLOW = {"policy": EDM, "sampler": "euler", "num_steps": 800}


def metric(text: str, name: str, **labels) -> float:
    sel = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    m = re.search(rf"^{re.escape(name)}{{{re.escape(sel)}}} (\S+)$", text, re.MULTILINE) \
        if labels else re.search(rf"^{re.escape(name)} (\S+)$", text, re.MULTILINE)
    return float(m.group(1)) if m else 0.0


@pytest.fixture(scope="module")
def window(square_demos):
    return flat(windows(square_demos, 1)[0])


@pytest.fixture(scope="module")
def server(tiny_bundle):
    with running(tiny_bundle, header_timeout_s=1.0, body_timeout_s=1.0, max_nfe=200) as srv:
        yield srv


def test_huge_finite_observations_give_finite_actions_on_every_sampler(server, window):
    with httpx.Client(base_url=server.http_url, timeout=60) as client:
        for value in (1e20, -3e38, 3.4e38):
            obs = np.full_like(window, value).tolist()
            for policy, samplers in ((DDPM, ("ddpm", "ddim", "dpmpp", "ragdp-vp")),
                                     (EDM, ("euler", "heun", "dpmpp", "ragdp-vp", "ragdp-ve"))):
                for sampler in samplers:
                    r = client.post("/act", json={"policy": policy, "sampler": sampler,
                                                  "num_steps": 10, "observation": obs})
                    assert r.status_code == 200, (value, policy, sampler, r.text)
                    body = r.json()
                    assert np.isfinite(body["actions"]).all()
                    if body["retrieval"] is not None:
                        assert np.isfinite(body["retrieval"]["distance"])


def _nan_loader(bundle: Path):
    """The real tiny bundle with the EDM network's weights made NaN (a corrupted model)."""
    def load():
        entries = load_entries([BundleRef(path=bundle)])
        for e in entries:
            if e.name == EDM:
                with torch.no_grad():
                    for p in e.policy.net.parameters():
                        p.fill_(float("nan"))
        return entries
    return load


def test_non_finite_actions_are_an_error_never_a_200(tiny_bundle, window):
    with running(tiny_bundle, loader=_nan_loader(tiny_bundle)) as srv:
        r = httpx.post(f"{srv.http_url}/act", json={"policy": EDM, "sampler": "dpmpp",
                                                    "num_steps": 3, "observation": window.tolist()})
        assert r.status_code == 500 and r.json()["code"] == "internal"
        assert "non-finite" in r.json()["detail"] and r.json()["request_id"]
        grpc_client = GrpcTransport(srv.grpc_target, retry=RetryPolicy(budget_s=5))
        t = time.monotonic()
        with pytest.raises(RequestRejected) as e:
            grpc_client.act(c.ActRequest(observation=window, policy=EDM, sampler="dpmpp",
                                         num_steps=3))
        grpc_client.close()
        assert e.value.code == c.Code.INTERNAL and time.monotonic() - t < 2   # not retried
        ok = httpx.post(f"{srv.http_url}/act", json={"policy": DDPM, "num_steps": 3,
                                                     "observation": window.tolist()})
        assert ok.status_code == 200                       # the other policy still serves
        text = httpx.get(f"{srv.http_url}/metrics").text
    assert metric(text, "ragdp_failed_total", policy=EDM, reason="non_finite") == 2
    assert metric(text, "ragdp_requests_total", policy=EDM, sampler="dpmpp", transport="grpc",
                  status="internal") == 1          # one attempt: INTERNAL is not retried


class _BuggyCheck:
    """Fault injection: a policy whose request validation hits a bug (an exception nothing
    expects, as CTM's 40-step schedule once raised a plain ValueError)."""

    def __init__(self, policy):
        self._policy = policy

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def check_obs(self, obs):
        raise KeyError("a bug")


def test_an_unexpected_exception_is_internal_json_logged_and_counted(tiny_bundle, window,
                                                                    caplog):
    def load():
        entries = load_entries([BundleRef(path=tiny_bundle)])
        for e in entries:
            if e.name == EDM:
                e.policy = _BuggyCheck(e.policy)
        return entries

    with running(tiny_bundle, loader=load) as srv:
        r = httpx.post(f"{srv.http_url}/act", json={"policy": EDM,
                                                    "observation": window.tolist()},
                       headers={"x-request-id": "probe-42"})
        assert r.status_code == 500 and r.headers["content-type"] == "application/json"
        assert r.json() == {"detail": "internal error (KeyError); request probe-42 is in the "
                                      "server log", "code": "internal", "request_id": "probe-42"}
        ch = grpc.insecure_channel(srv.grpc_target)
        with pytest.raises(grpc.RpcError) as e:
            from ragdp_wire.v1 import policy_pb2_grpc
            policy_pb2_grpc.PolicyServiceStub(ch).Act(
                pb.ActRequest(policy=EDM, flat=array_to_tensor(window)), timeout=10)
        ch.close()
        assert e.value.code() == grpc.StatusCode.INTERNAL
        assert dict(e.value.trailing_metadata())["ragdp-code"] == "internal"
        text = httpx.get(f"{srv.http_url}/metrics").text
    assert metric(text, "ragdp_requests_total", policy=EDM, sampler="default", transport="http",
                  status="internal") == 1
    assert any("probe-42" in rec.getMessage() for rec in caplog.records)


def test_a_request_over_the_nfe_cap_is_refused(server, window):
    r = httpx.post(f"{server.http_url}/act", json={"policy": EDM, "sampler": "heun",
                                                   "num_steps": 1000,
                                                   "observation": window.tolist()})
    assert r.status_code == 422 and "1999 network evaluations" in r.json()["detail"]
    assert "cap of 200" in r.json()["detail"]
    listed = httpx.get(f"{server.http_url}/v1/policies").json()["policies"]
    assert {p["max_nfe"] for p in listed} == {200}


def test_grpc_impossible_tensors_are_invalid_argument_and_not_retried(server, window):
    client = GrpcTransport(server.grpc_target, retry=RetryPolicy(budget_s=10))
    before = metric(httpx.get(f"{server.http_url}/metrics").text, "ragdp_requests_total",
                    policy="unknown", sampler="invalid", transport="grpc",
                    status="invalid_argument")
    for shape, data in (([1] * 40, [0.0]), ([2**40, 2**40], [0.0]), ([2**62, 2**62, 0], [])):
        ch = grpc.insecure_channel(server.grpc_target)
        from ragdp_wire.v1 import policy_pb2_grpc
        stub = policy_pb2_grpc.PolicyServiceStub(ch)
        with pytest.raises(grpc.RpcError) as e:
            stub.Act(pb.ActRequest(policy=EDM, flat=pb.Tensor(shape=shape, data=data)),
                     timeout=10)
        ch.close()
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(e.value.trailing_metadata())["ragdp-code"] == "invalid_argument"
    t = time.monotonic()
    with pytest.raises(RequestRejected):
        client.act(c.ActRequest(observation=np.zeros((2, 22), np.float32), policy=EDM))
    assert time.monotonic() - t < 2
    client.close()
    after = metric(httpx.get(f"{server.http_url}/metrics").text, "ragdp_requests_total",
                   policy="unknown", sampler="invalid", transport="grpc",
                   status="invalid_argument")
    assert after == before + 3


def test_impossible_tensors_log_no_traceback(server, caplog):
    from ragdp_wire.v1 import policy_pb2_grpc
    ch = grpc.insecure_channel(server.grpc_target)
    stub = policy_pb2_grpc.PolicyServiceStub(ch)
    with caplog.at_level("INFO"):
        for _ in range(5):
            with pytest.raises(grpc.RpcError) as e:
                stub.Act(pb.ActRequest(policy=EDM, flat=pb.Tensor(shape=[2**62, 2**62, 0])),
                         timeout=10)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "impossible tensor" in e.value.details()
    ch.close()
    assert not [r for r in caplog.records if r.exc_info or r.levelname == "ERROR"]


def test_error_details_echo_client_text_bounded(server, window):
    huge = "x" * 900_000
    r = httpx.post(f"{server.http_url}/act", timeout=60,
                   json={"policy": huge, "observation": window.tolist()})
    assert r.status_code == 422 and len(r.json()["detail"]) < 2100
    assert "more characters" in r.json()["detail"]
    r = httpx.post(f"{server.http_url}/act", timeout=60,
                   json={"policy": EDM, "observation": {huge: [[0.0]] * 2}})
    assert r.status_code == 422 and len(r.json()["detail"]) < 2100
    from ragdp_wire.v1 import policy_pb2_grpc
    ch = grpc.insecure_channel(server.grpc_target)
    with pytest.raises(grpc.RpcError) as e:
        policy_pb2_grpc.PolicyServiceStub(ch).Act(
            pb.ActRequest(policy=huge, flat=array_to_tensor(window)), timeout=10)
    ch.close()
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and len(e.value.details()) < 2100


def test_sessions_belong_to_the_authenticated_caller_not_the_header_text(tiny_bundle, window):
    warm = {"policy": EDM, "sampler": "ragdp-warm", "num_steps": 1,
            "observation": window.tolist(), "session": "robot-1", "seed": 1}
    with running(tiny_bundle, api_key="K") as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60) as cl:
        first = cl.post("/act", json=warm, headers={"Authorization": "Bearer K"})
        again = cl.post("/act", json=warm, headers={"x-api-key": "K"})
        assert first.status_code == again.status_code == 200
        assert first.json()["start"] != "warm" and again.json()["start"] == "warm"
        assert len(srv.service.sessions) == 1
        # gRPC names the caller by the same rule: the same key at the same address
        from ragdp_wire.v1 import policy_pb2_grpc
        with grpc.insecure_channel(srv.grpc_target) as ch:
            r = policy_pb2_grpc.PolicyServiceStub(ch).Act(
                pb.ActRequest(policy=EDM, flat=array_to_tensor(window), sampler="ragdp-warm",
                              num_steps=1, session="robot-1", seed=1),
                metadata=(("authorization", "bearer K"),), timeout=60)
        assert r.start == "warm" and len(srv.service.sessions) == 1


def test_a_missing_api_key_is_refused_coded_and_counted_alike_on_both_transports(tiny_bundle,
                                                                                   window):
    from ragdp_wire.v1 import policy_pb2_grpc
    counted = {"policy": "unknown", "sampler": "invalid", "status": "unauthenticated"}
    req = pb.ActRequest(policy=EDM, flat=array_to_tensor(window), num_steps=1)
    with running(tiny_bundle, api_key="K") as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60) as cl, \
            grpc.insecure_channel(srv.grpc_target) as ch:
        stub = policy_pb2_grpc.PolicyServiceStub(ch)
        r = cl.post("/act", json={"policy": EDM, "observation": window.tolist()},
                    headers={"x-api-key": "wrong", "X-Request-Id": "robot-7.call-1"})
        assert r.status_code == 401 and r.json()["code"] == "unauthenticated"
        assert r.headers["x-request-id"] == r.json()["request_id"] == "robot-7.call-1"
        assert r.headers["www-authenticate"] == "Bearer" and "retry-after" not in r.headers
        calls = (lambda md: stub.Act(req, metadata=md, timeout=10),
                 lambda md: list(stub.StreamAct(iter([req]), metadata=md, timeout=10)),
                 lambda md: stub.ListPolicies(pb.ListPoliciesRequest(), metadata=md,
                                              timeout=10))
        ids = []
        for call, md in zip(calls, ((("x-request-id", "robot-7.call-2"),),
                                    (("authorization", "Bearer wrong"),),
                                    (("x-api-key", "wrong"), ("x-request-id", "bad id!")))):
            with pytest.raises(grpc.RpcError) as e:
                call(md)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert "API key" in e.value.details()
            trailer = dict(e.value.trailing_metadata())
            assert trailer["ragdp-code"] == "unauthenticated"
            ids.append(trailer["x-request-id"])
        # the client's id when well formed, else a new one: HTTP's rule
        assert ids[0] == "robot-7.call-2" and ids[2] != "bad id!" and len(set(ids)) == 3
        text = cl.get("/metrics", headers={"x-api-key": "K"}).text
        assert metric(text, "ragdp_requests_total", transport="http", **counted) == 1
        assert metric(text, "ragdp_requests_total", transport="grpc", **counted) == 3


def test_one_caller_cannot_evict_another_callers_sessions():
    from ragdp.warm import Previous
    from service.sessions import SessionStore
    store = SessionStore(capacity=100, ttl_s=60, per_caller=3)
    robot = SessionStore.key("s", EDM, "key@10.0.0.7")
    store.put(robot, Previous(np.zeros((16, 7), np.float32), np.zeros(46, np.float32)))
    for i in range(50):
        store.put(SessionStore.key(f"flood-{i}", EDM, "key@10.0.0.99"),
                  Previous(np.zeros((16, 7), np.float32), np.zeros(46, np.float32)))
    assert store.get(robot) is not None and len(store) == 4
    assert store.owned("key@10.0.0.99") == 3 and store.owned("key@10.0.0.7") == 1


def _raw(port: int, data: bytes) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    if data:
        s.sendall(data)
    return s


def _closed_within(s: socket.socket, seconds: float) -> tuple[bool, bytes]:
    """Whether the server closes `s` within `seconds`, and what it sent before."""
    s.settimeout(seconds)
    got = b""
    try:
        while True:
            chunk = s.recv(4096)
            if not chunk:
                return True, got
            got += chunk
    except TimeoutError:
        return False, got
    finally:
        s.close()


def test_slow_and_idle_connections_are_cut(server):
    port = int(server.http_url.rsplit(":", 1)[1])
    t = time.monotonic()
    idle = _raw(port, b"")
    half = _raw(port, b"POST /act HTTP/1.1\r\nHost: x\r\nContent-")
    body = _raw(port, b"POST /act HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
                      b"transfer-encoding: chunked\r\n\r\n5\r\n{\"obs\r\n")
    for s in (idle, half):
        closed, got = _closed_within(s, 5)
        assert closed and got == b""
    closed, got = _closed_within(body, 5)
    assert closed and got.startswith(b"HTTP/1.1 408") and b'"request_timeout"' in got
    assert time.monotonic() - t < 6                   # header and body limits are 1 s here
    assert httpx.get(f"{server.http_url}/healthz").status_code == 200


def test_requests_of_clients_that_went_away_are_not_computed(tiny_bundle, window):
    obs = window.tolist()
    with running(tiny_bundle, max_batch=1, queue_size=64) as srv:
        port = int(srv.http_url.rsplit(":", 1)[1])
        busy = threading.Thread(target=httpx.post, args=(f"{srv.http_url}/act",),
                                kwargs={"json": {**SLOW, "num_steps": 999, "observation": obs},
                                        "timeout": 120})
        busy.start()
        until(lambda: running_jobs(srv) == 1, what="the busy request to run")
        body = httpx.Request("POST", "/act", json={**SLOW, "observation": obs}).content
        head = (f"POST /act HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
                f"content-length: {len(body)}\r\n\r\n").encode()
        socks = [_raw(port, head + body) for _ in range(20)]
        until(lambda: srv.service.batcher.depth == 20, what="the 20 requests to be queued")
        for s in socks:
            s.close()
        busy.join(120)
        b = srv.service.batcher
        until(lambda: b.depth == 0 and running_jobs(srv) == 0,
              what="every queued request to be dropped or computed")
        text = srv.service.metrics.render().decode()
    computed = metric(text, "ragdp_batch_size_count", policy=EDM)
    dropped = metric(text, "ragdp_dropped_total", policy=EDM, reason="cancelled")
    assert dropped >= 15 and computed <= 6, (dropped, computed)


def test_a_request_that_starts_in_time_is_answered_even_if_it_ends_late(server, window):
    r = httpx.post(f"{server.http_url}/act", timeout=60,
                   json={**SLOW, "num_steps": 150, "observation": window.tolist(),
                         "timeout_ms": 5})
    assert r.status_code == 200, r.text


def test_background_server_start_honours_its_timeout(tiny_bundle):
    from test_service_support import settings
    srv = BackgroundServer(settings(tiny_bundle))
    with pytest.raises(TimeoutError):
        srv.start(timeout=1e-4)
    srv.stop()


def test_sigterm_with_work_queued_answers_everything_and_exits_zero(tiny_bundle, window):
    http_port, grpc_port = free_port(), free_port()
    env = {**os.environ, "RAGDP_SHUTDOWN_GRACE_S": "0.5", "RAGDP_MAX_NFE": "2000",
           "RAGDP_MAX_BATCH": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "service", "--bundle", str(tiny_bundle),
                             "--http-port", str(http_port), "--grpc-port", str(grpc_port)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    url = f"http://127.0.0.1:{http_port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)

        async def flood():
            async with httpx.AsyncClient(base_url=url, timeout=120) as client:
                tasks = [asyncio.create_task(client.post("/act", json={
                    **SLOW, "num_steps": 999, "observation": window.tolist()}))
                    for _ in range(12)]
                # SIGTERM once all 12 are in: one running, 11 queued (max batch 1)
                deadline = time.monotonic() + 60
                while metric((await client.get("/metrics")).text, "ragdp_queue_depth") < 11:
                    assert time.monotonic() < deadline, "the 12 requests were not all queued"
                    await asyncio.sleep(0.02)
                proc.send_signal(signal.SIGTERM)
                return await asyncio.gather(*tasks, return_exceptions=True)

        answers = asyncio.run(flood())
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "terminate called" not in err
    statuses = [a.status_code for a in answers if isinstance(a, httpx.Response)]
    assert len(statuses) == 12, answers
    assert 200 in statuses and 503 in statuses
    for a in answers:
        assert a.headers["content-type"] == "application/json"
        if a.status_code == 503:
            assert a.json()["code"] == "unavailable" and "not computed" in a.json()["detail"]
