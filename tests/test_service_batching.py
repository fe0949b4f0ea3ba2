"""The batching queue (service/batching.py) through both transports: micro-batching (and that
it does not change results), the bounded queue, deadlines, readiness and the API key."""

from __future__ import annotations

import asyncio
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from test_service_support import flat, running, running_jobs, stub, until, windows

from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.wire import array_to_tensor, tensor_to_array
from service.config import BundleRef
from service.registry import load_entries

EDM, DDPM = "square_ph-edm", "square_ph-ddpm"
SLOW = {"policy": EDM, "sampler": "euler", "num_steps": 800}     # ~0.1-0.3 s on this machine


def metric(text: str, name: str, **labels) -> float:
    sel = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    m = re.search(rf"^{re.escape(name)}{{{re.escape(sel)}}} (\S+)$", text, re.MULTILINE) \
        if labels else re.search(rf"^{re.escape(name)} (\S+)$", text, re.MULTILINE)
    return float(m.group(1)) if m else 0.0


@pytest.fixture(scope="module")
def wins(square_demos):
    return windows(square_demos, 6)


def _ragdp_request(w, seed):
    return {"policy": DDPM, "sampler": "ragdp-vp", "leap_ratio": 0.5, "num_steps": 20,
            "seed": seed, "observation": flat(w).tolist(), "return_chunk": True}


def test_batching_across_transports_keeps_results(tiny_bundle, wins):
    """Six concurrent requests with one plan (3 HTTP, 3 gRPC) run as one batch of 6 once the
    runtime has seen that concurrency, and each row equals the same request computed alone."""
    seeds = [5, 6, 7, 8, 9, 10]
    with running(tiny_bundle, max_batch=8, max_wait_ms=400) as srv:
        channel, s = stub(srv.grpc_target)

        def call(i: int, barrier: threading.Barrier):
            body = _ragdp_request(wins[i], seeds[i])
            barrier.wait()
            if i % 2 == 0:
                r = httpx.post(f"{srv.http_url}/act", json=body, timeout=30).json()
                return np.array(r["chunk"]), r["batch_size"], r["retrieval"]["demo"]
            r = s.Act(pb.ActRequest(policy=DDPM, flat=array_to_tensor(flat(wins[i])),
                                    sampler="ragdp-vp", leap_ratio=0.5, num_steps=20,
                                    seed=seeds[i], return_chunk=True), timeout=30)
            return tensor_to_array(r.chunk, "chunk"), r.batch_size, r.retrieval.demo

        def burst():
            barrier = threading.Barrier(6)
            with ThreadPoolExecutor(6) as ex:
                return list(ex.map(call, range(6), [barrier] * 6))

        # the runtime learns "6 at once": the burst queues behind a slow request of another
        # kind, so all six are in flight together however loaded the machine is
        slow = threading.Thread(target=httpx.post, args=(f"{srv.http_url}/act",), kwargs={
            "json": {**SLOW, "observation": flat(wins[0]).tolist()}, "timeout": 60})
        slow.start()
        until(lambda: running_jobs(srv) == 1, what="the slow request to run")
        burst()
        slow.join()
        before = httpx.get(f"{srv.http_url}/metrics").text
        batched = burst()
        channel.close()
        text = httpx.get(f"{srv.http_url}/metrics").text
    assert [b for _, b, _ in batched] == [6] * 6
    for name, grew in (("ragdp_batch_size_count", 1), ("ragdp_batch_size_sum", 6)):
        assert metric(text, name, policy=DDPM) - metric(before, name, policy=DDPM) == grew

    with running(tiny_bundle, max_batch=1) as srv:
        with httpx.Client(base_url=srv.http_url, timeout=30) as c:
            alone = [c.post("/act", json=_ragdp_request(w, sd)).json()
                     for w, sd in zip(wins, seeds)]
    for (chunk, _, demo), a in zip(batched, alone):
        assert a["batch_size"] == 1 and a["retrieval"]["demo"] == demo
        np.testing.assert_allclose(chunk, np.array(a["chunk"]), rtol=1e-5, atol=1e-5)
    # different seeds give different rows: the seeds really are per row
    assert not np.allclose(batched[0][0], batched[2][0])


def test_one_client_is_not_kept_waiting_for_company(tiny_bundle, wins):
    """Batching waits only for the company recent concurrency predicts: a lone client's
    requests start at once even with a long max wait."""
    with running(tiny_bundle, max_batch=16, max_wait_ms=500) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=30) as c:
        replies = [c.post("/act", json=_ragdp_request(wins[i % 6], i)).json()
                   for i in range(8)]
    assert all(r["batch_size"] == 1 for r in replies)
    assert max(r["timing_ms"]["queue"] for r in replies) < 250     # never the 500 ms wait


@pytest.mark.slow
def test_overload_is_refused_at_once(tiny_bundle, wins):
    obs = flat(wins[0]).tolist()
    with running(tiny_bundle, max_batch=1, queue_size=1) as srv:
        async def fire(n: int):
            async with httpx.AsyncClient(base_url=srv.http_url, timeout=60) as c:
                async def one():
                    t = time.perf_counter()
                    r = await c.post("/act", json={**SLOW, "observation": obs})
                    return r, time.perf_counter() - t
                return await asyncio.gather(*(one() for _ in range(n)))

        t0 = time.perf_counter()
        results = asyncio.run(fire(10))
        wall = time.perf_counter() - t0
        ok = [r for r, _ in results if r.status_code == 200]
        refused = [(r, dt) for r, dt in results if r.status_code == 503]
        assert len(ok) + len(refused) == 10
        assert ok and refused, [r.status_code for r, _ in results]
        assert len(ok) <= 6           # 1 running + 1 queued at any time
        for r, _ in refused:
            assert r.json()["code"] == "resource_exhausted" and "capacity" in r.json()["detail"]
            assert r.headers["retry-after"] == "1"
        # refused at once: every refusal came back before the first computed answer
        first_ok = min(dt for r, dt in results if r.status_code == 200)
        assert max(dt for _, dt in refused) < first_ok < wall
        assert all(len(r.json()["actions"]) == 8 for r in ok)

        channel, s = stub(srv.grpc_target)
        req = pb.ActRequest(policy=EDM, flat=array_to_tensor(flat(wins[0])), sampler="euler",
                            num_steps=800)
        futures = [s.Act.future(req, timeout=60) for _ in range(10)]
        codes = []
        for f in futures:
            try:
                f.result()
                codes.append(grpc.StatusCode.OK)
            except grpc.RpcError as e:
                codes.append(e.code())
        channel.close()
        assert grpc.StatusCode.OK in codes and grpc.StatusCode.RESOURCE_EXHAUSTED in codes
        assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}
        text = httpx.get(f"{srv.http_url}/metrics").text
        assert metric(text, "ragdp_requests_total", policy=EDM, sampler="euler",
                      transport="http", status="resource_exhausted") == len(refused)
        assert metric(text, "ragdp_queue_depth") == 0
        # and it still serves normally afterwards
        assert httpx.post(f"{srv.http_url}/act", json={"policy": EDM, "observation": obs}
                          ).status_code == 200


@pytest.mark.slow
def test_deadline_while_queued_is_not_computed(tiny_bundle, wins):
    obs = flat(wins[0]).tolist()
    with running(tiny_bundle, max_batch=1, queue_size=8) as srv:
        with ThreadPoolExecutor(3) as ex:
            slow = [ex.submit(httpx.post, f"{srv.http_url}/act",
                              json={**SLOW, "observation": obs}, timeout=60) for _ in range(2)]
            until(lambda: running_jobs(srv) == 1 and srv.service.batcher.depth == 1,
                  what="one slow request running, the other queued")
            late = httpx.post(f"{srv.http_url}/act", timeout=60,
                              json={**SLOW, "observation": obs, "timeout_ms": 30})
            header = httpx.post(f"{srv.http_url}/act", timeout=60,
                                json={**SLOW, "observation": obs},
                                headers={"X-Request-Timeout-Ms": "30"})
            channel, s = stub(srv.grpc_target)
            with pytest.raises(grpc.RpcError) as e:
                s.Act(pb.ActRequest(policy=EDM, flat=array_to_tensor(flat(wins[0])),
                                    sampler="euler", num_steps=800), timeout=0.03)
            channel.close()
            assert all(f.result().status_code == 200 for f in slow)
        assert late.status_code == 504 and "deadline" in late.json()["detail"]
        assert header.status_code == 504
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED

        def dropped(text: str) -> float:
            return metric(text, "ragdp_dropped_total", policy=EDM, reason="deadline") + \
                metric(text, "ragdp_dropped_total", policy=EDM, reason="cancelled")
        def all_dropped() -> str | None:
            text = srv.service.metrics.render().decode()
            return text if dropped(text) >= 3 else None
        # the gRPC call's cancellation reaches the server after its client gave up
        text = until(all_dropped, what="the three late requests to be dropped")
    # only the two slow requests ran; the three late ones were dropped from the queue
    assert metric(text, "ragdp_batch_size_sum", policy=EDM) == 2
    assert dropped(text) == 3


def test_not_ready_until_loaded_and_warmed(tiny_bundle, wins):
    gate = threading.Event()
    refs = [BundleRef(path=tiny_bundle)]

    def slow_loader():
        assert gate.wait(60)
        return load_entries(refs)

    with running(tiny_bundle, loader=slow_loader, ready=False) as srv:
        with httpx.Client(base_url=srv.http_url, timeout=10) as c:
            r = c.get("/readyz")
            assert r.status_code == 503 and "loading" in r.json()["detail"]
            assert c.get("/healthz").status_code == 200
            act = c.post("/act", json={"policy": EDM, "observation": flat(wins[0]).tolist()})
            assert act.status_code == 503 and act.json()["code"] == "unavailable"
            assert "ragdp_ready 0.0" in c.get("/metrics").text
            with grpc.insecure_channel(srv.grpc_target) as ch:
                h = health_pb2_grpc.HealthStub(ch)
                assert h.Check(health_pb2.HealthCheckRequest(), timeout=5).status == \
                    health_pb2.HealthCheckResponse.NOT_SERVING
                gate.set()
                srv.wait_ready()
                assert h.Check(health_pb2.HealthCheckRequest(), timeout=5).status == \
                    health_pb2.HealthCheckResponse.SERVING
            assert c.get("/readyz").status_code == 200


def test_api_key_on_both_transports(tiny_bundle, wins):
    key = "s3cret-key"
    body = {"policy": EDM, "observation": flat(wins[0]).tolist(), "num_steps": 4}
    with running(tiny_bundle, api_key=key) as srv:
        with httpx.Client(base_url=srv.http_url, timeout=10) as c:
            assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"x-api-key": "wrong"}):
                r = c.post("/act", json=body, headers=headers)
                assert r.status_code == 401 and "API key" in r.json()["detail"]
            assert c.get("/v1/policies").status_code == 401
            assert c.get("/metrics").status_code == 401
            assert c.post("/act", json=body, headers={"Authorization": f"Bearer {key}"}
                          ).status_code == 200
            assert c.post("/act", json=body, headers={"x-api-key": key}).status_code == 200
        channel, s = stub(srv.grpc_target)
        req = pb.ActRequest(policy=EDM, flat=array_to_tensor(flat(wins[0])), num_steps=4)
        for md in ((), (("authorization", "Bearer wrong"),)):
            with pytest.raises(grpc.RpcError) as e:
                s.Act(req, metadata=md, timeout=10)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as e:
            list(s.StreamAct(iter([req]), timeout=10))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert s.Act(req, metadata=(("authorization", f"Bearer {key}"),), timeout=10).nfe == 4
        assert s.Act(req, metadata=(("x-api-key", key),), timeout=10).nfe == 4
        assert len(s.ListPolicies(pb.ListPoliciesRequest(), metadata=(("x-api-key", key),),
                                  timeout=10).policies) == 2
        health = health_pb2_grpc.HealthStub(channel)
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=5).status == \
            health_pb2.HealthCheckResponse.SERVING
        channel.close()
