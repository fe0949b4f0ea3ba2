"""The gRPC API (Act, StreamAct, ListPolicies, health, reflection) against a real server."""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from test_service_support import KEYS, flat, running, stub, windows

from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.wire import array_to_tensor, tensor_to_array

EDM, DDPM = "square_ph-edm", "square_ph-ddpm"


@pytest.fixture(scope="module")
def server(tiny_bundle):
    with running(tiny_bundle) as srv:
        yield srv


@pytest.fixture(scope="module")
def grpc_stub(server):
    channel, s = stub(server.grpc_target)
    yield s
    channel.close()


@pytest.fixture(scope="module")
def wins(square_demos):
    return windows(square_demos, 4)


def test_list_policies(grpc_stub):
    r = grpc_stub.ListPolicies(pb.ListPoliciesRequest(), timeout=10)
    by_name = {p.name: p for p in r.policies}
    assert set(by_name) == {DDPM, EDM}
    p = by_name[EDM]
    assert (p.model, p.obs_dim, p.action_dim, p.n_obs_steps, p.horizon, p.n_action_steps) == \
        ("ve", 23, 7, 2, 16, 8)
    assert list(p.observation_keys) == KEYS and dict(p.observation_dims)["object"] == 14
    assert "ragdp-ve" in p.samplers and p.defaults.sampler
    assert len(p.fingerprint) == 64 and p.fingerprint != by_name[DDPM].fingerprint


def test_act_flat_and_keyed_match_http(server, grpc_stub, wins):
    w = wins[0]
    req = pb.ActRequest(policy=EDM, flat=array_to_tensor(flat(w)), sampler="ragdp-ve",
                        leap_ratio=0.75, seed=11, return_chunk=True)
    r = grpc_stub.Act(req, timeout=10)
    actions = tensor_to_array(r.actions, "actions")
    assert actions.shape == (8, 7) and tuple(r.chunk.shape) == (16, 7)
    assert (r.sampler, r.seed, r.leap_ratio, r.batch_size) == ("ragdp-ve", 11, 0.75, 1)
    assert r.nfe == 10 and r.HasField("retrieval") and r.retrieval.demo.startswith("demo_")
    assert r.timing_ms.total >= r.timing_ms.denoise > 0 and r.start == "retrieved"
    keyed = pb.ActRequest(policy=EDM, sampler="ragdp-ve", leap_ratio=0.75, seed=11)
    for k, v in w.items():
        keyed.keyed.keys[k].CopyFrom(array_to_tensor(v))
    r2 = grpc_stub.Act(keyed, timeout=10)
    np.testing.assert_allclose(tensor_to_array(r2.actions, "a"), actions, atol=1e-6)
    assert not r2.HasField("chunk")
    h = httpx.post(f"{server.http_url}/act", json={
        "policy": EDM, "observation": flat(w).tolist(), "sampler": "ragdp-ve",
        "leap_ratio": 0.75, "seed": 11}).json()
    np.testing.assert_allclose(h["actions"], actions, atol=1e-6)
    plain = grpc_stub.Act(pb.ActRequest(policy=DDPM, flat=array_to_tensor(flat(w)),
                                        sampler="ddim", num_steps=4), timeout=10)
    assert not plain.HasField("retrieval") and plain.nfe == 4
    # the seed the server drew is the one it sampled with: sent back, it gives the same actions
    # (and another seed other actions)
    again = [grpc_stub.Act(pb.ActRequest(policy=DDPM, flat=array_to_tensor(flat(w)),
                                         sampler="ddim", num_steps=4, seed=s), timeout=10)
             for s in (plain.seed, (plain.seed + 1) % 2**64)]
    np.testing.assert_array_equal(tensor_to_array(again[0].actions, "a"),
                                  tensor_to_array(plain.actions, "a"))
    assert not np.allclose(tensor_to_array(again[1].actions, "a"),
                           tensor_to_array(plain.actions, "a"))


def test_stream_act_session(grpc_stub, wins):
    """A rollout: the first request sets the session; later ones inherit and step the seed."""
    first = pb.ActRequest(policy=DDPM, flat=array_to_tensor(flat(wins[0])), sampler="ragdp-vp",
                          leap_ratio=0.5, num_steps=20, seed=100)
    rest = [pb.ActRequest(flat=array_to_tensor(flat(w))) for w in wins[1:]]
    replies = list(grpc_stub.StreamAct(iter([first, *rest]), timeout=20))
    assert len(replies) == len(wins)
    assert [r.seed for r in replies] == [100, 101, 102, 103]
    assert all((r.policy, r.sampler, r.num_steps, r.leap_ratio, r.nfe) ==
               (DDPM, "ragdp-vp", 20, 0.5, 10) for r in replies)
    # each step equals the same request sent alone
    for w, r, seed in zip(wins, replies, (100, 101, 102, 103)):
        alone = grpc_stub.Act(pb.ActRequest(policy=DDPM, flat=array_to_tensor(flat(w)),
                                            sampler="ragdp-vp", leap_ratio=0.5, num_steps=20,
                                            seed=seed), timeout=10)
        np.testing.assert_allclose(tensor_to_array(r.actions, "a"),
                                   tensor_to_array(alone.actions, "a"), atol=1e-6)
    # a bad message ends the stream with INVALID_ARGUMENT after the good ones
    bad = pb.ActRequest(flat=pb.Tensor(shape=[2, 22], data=[0.0] * 44))
    it = grpc_stub.StreamAct(iter([first, bad]), timeout=20)
    assert next(it).seed == 100
    with pytest.raises(grpc.RpcError) as e:
        next(it)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "2 steps x 23 values" in e.value.details()


@pytest.mark.parametrize("req,words", [
    (pb.ActRequest(policy=EDM), "observation: required"),
    (pb.ActRequest(policy=EDM, flat=pb.Tensor(shape=[2, 23], data=[0.0] * 40)),
     "shape [2, 23] needs 46 values, got 40"),
    (pb.ActRequest(policy=EDM, flat=pb.Tensor(shape=[2, -23], data=[])), "negative dimension"),
    (pb.ActRequest(flat=pb.Tensor(shape=[2, 23], data=[0.0] * 46)), "policy: required"),
    (pb.ActRequest(policy="x", flat=pb.Tensor(shape=[2, 23], data=[0.0] * 46)),
     "unknown policy 'x'"),
    (pb.ActRequest(policy=EDM, sampler="ddpm", flat=pb.Tensor(shape=[2, 23], data=[0.0] * 46)),
     "not valid for a VE model"),
    (pb.ActRequest(policy=EDM, sampler="ragdp-ve", leap_ratio=float("nan"),
                   flat=pb.Tensor(shape=[2, 23], data=[0.0] * 46)), "leap_ratio must be in"),
    (pb.ActRequest(policy=EDM, num_steps=-3, flat=pb.Tensor(shape=[2, 23], data=[0.0] * 46)),
     "num_steps must be in"),
    (pb.ActRequest(policy=EDM, flat=pb.Tensor(shape=[2, 23], data=[float("inf")] * 46)),
     "NaN and infinity are not allowed"),
    (pb.ActRequest(policy=EDM,
                   keyed=pb.KeyedObservation(keys={"x": pb.Tensor(shape=[2, 1], data=[0, 0])})),
     "unknown key(s) ['x']"),
])
def test_invalid_argument(grpc_stub, req, words):
    with pytest.raises(grpc.RpcError) as e:
        grpc_stub.Act(req, timeout=10)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert words in e.value.details()


def test_health_and_reflection(server):
    with grpc.insecure_channel(server.grpc_target) as ch:
        h = health_pb2_grpc.HealthStub(ch)
        for name in ("", "ragdp.v1.PolicyService"):
            r = h.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
            assert r.status == health_pb2.HealthCheckResponse.SERVING
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        resp = next(refl.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5))
        names = {s.name for s in resp.list_services_response.service}
        assert {"ragdp.v1.PolicyService", "grpc.health.v1.Health"} <= names
    text = httpx.get(f"{server.http_url}/metrics").text
    assert 'transport="grpc"' in text
