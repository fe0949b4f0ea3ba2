"""The server side of real-time execution (issue 32): a request's committed actions are held
fixed in the chunk by every sampler (inpainting by replacement), rows without any run as
without it, HTTP and gRPC agree, and bad prefixes are refused; ragdp-warm shifts by the steps
the request says were executed."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from test_service_support import flat, running, windows

from ragdp.bundle import load_bundle
from ragdp_client import GrpcTransport, HttpTransport, RequestRejected
from ragdp_wire import contract as c

EDM, DDPM = "square_ph-edm", "square_ph-ddpm"


@pytest.fixture(scope="module")
def wins(square_demos):
    return [flat(w) for w in windows(square_demos, 4)]


@pytest.fixture(scope="module")
def bundle(tiny_bundle):
    return load_bundle(tiny_bundle)


def _prefix(policy, k: int, seed: int = 0) -> np.ndarray:
    """k plausible raw actions: inside the training range of each action dimension."""
    rng = np.random.default_rng(seed)
    lo = policy.action_norm.unnormalize(-np.ones(policy.action_dim, np.float32))
    hi = policy.action_norm.unnormalize(np.ones(policy.action_dim, np.float32))
    return (lo + rng.uniform(0.2, 0.8, (k, policy.action_dim)) * (hi - lo)).astype(np.float32)


@pytest.mark.parametrize("name", ["edm", "ddpm"])
def test_every_sampler_holds_the_committed_actions_and_leaves_other_rows_alone(bundle, wins,
                                                                               name):
    p = bundle.policies[name]
    obs = np.stack(wins[:2])
    for sampler in p.samplers:
        kw = {"num_steps": 4} if sampler in ("ddpm", "ddim", "dpmpp", "euler", "heun") else {}
        if sampler in ("ragdp-vp", "ragdp-ve"):
            kw = {"num_steps": 10, "leap_ratio": 0.7}
        plan = p.plan(sampler=sampler, **kw)
        k = 3 if sampler != "ragdp-warm" else p.max_committed
        prefix = _prefix(p, k)
        both = p.act(obs, plan, [5, 6], committed=[prefix, None])
        # the committed rows come back as committed (to float32 after the normalisers)
        np.testing.assert_allclose(both.actions[0][:min(k, p.horizons.n_action_steps)],
                                   prefix[:p.horizons.n_action_steps], atol=1e-4,
                                   err_msg=sampler)
        first = p.horizons.n_obs_steps - 1
        np.testing.assert_allclose(both.chunks[0][first:first + k], prefix, atol=1e-4)
        alone = p.act(obs[1:], plan, [6])
        np.testing.assert_allclose(both.chunks[1], alone.chunks[0], atol=1e-5, err_msg=sampler)
        free = p.act(obs[:1], plan, [5])
        if k < p.max_committed and plan.start != "retrieved-only":   # the rest is sampled,
            assert not np.allclose(free.chunks[0][first + k:],       # seeing the prefix
                                   both.chunks[0][first + k:], atol=1e-6), sampler
        assert both.nfe == free.nfe


def test_committed_and_executed_over_both_transports(tiny_bundle, bundle, wins):
    p = bundle.policies["edm"]
    prefix = _prefix(p, 4, seed=1)
    with running(tiny_bundle) as srv:
        http, grpc_ = HttpTransport(srv.http_url), GrpcTransport(srv.grpc_target)
        try:
            listed = {x.name: x for x in http.policies()}
            assert listed[EDM].max_committed == p.max_committed
            for t in (http, grpc_):
                req = c.ActRequest(observation=wins[0], policy=EDM, seed=3, committed=prefix,
                                   return_chunk=True, sampler="ragdp-sde")
                r = t.act(req)
                np.testing.assert_allclose(r.actions[:4], prefix, atol=1e-4)
            a = http.act(req)
            b = grpc_.act(req)
            np.testing.assert_array_equal(a.actions, b.actions)
            # a session's second call, shifted by 3 executed steps, alike on both
            for t in (http, grpc_):
                t.act(c.ActRequest(observation=wins[0], policy=EDM, seed=4, session="s-" +
                                   type(t).__name__, reset=True, sampler="ragdp-warm"))
            nxt = [t.act(c.ActRequest(observation=wins[1], policy=EDM, seed=5,
                                      session="s-" + type(t).__name__, executed_steps=3,
                                      committed=prefix[:2], sampler="ragdp-warm"))
                   for t in (http, grpc_)]
            assert nxt[0].start == nxt[1].start == "warm"
            np.testing.assert_array_equal(nxt[0].actions, nxt[1].actions)
            # refused: too many, the wrong width, not finite, a negative count
            bad = [dict(committed=np.zeros((p.max_committed + 1, p.action_dim), np.float32)),
                   dict(committed=np.zeros((2, p.action_dim + 1), np.float32)),
                   dict(committed=np.full((2, p.action_dim), np.nan, np.float32)),
                   dict(executed_steps=-1)]
            for kw in bad:
                for t in (http, grpc_):
                    with pytest.raises(RequestRejected) as e:
                        t.act(c.ActRequest(observation=wins[0], policy=EDM, **kw))
                    assert e.value.code == c.Code.INVALID_ARGUMENT, kw
            r = httpx.post(f"{srv.http_url}/act", json={"policy": EDM, "observation":
                                                        wins[0].tolist(), "committed": [[0.0]]})
            assert r.status_code == 422 and "committed" in r.json()["detail"]
        finally:
            http.close()
            grpc_.close()


def test_ragdp_warm_serves_a_policy_without_a_knowledge_base(bundle, wins):
    """Without a knowledge base ragdp-warm is the only ragdp sampler offered: a session's first
    call samples with the policy's own scheduler (same actions as asking for it), its later
    calls warm-start from the previous chunk at the request's NFE; a batch mixing both answers
    each row as alone."""
    import copy
    p = copy.copy(bundle.policies["ddpm"])
    p.kb, p._plans, p._jump = None, {}, None
    assert [s for s in p.samplers if s.startswith("ragdp")] == ["ragdp-warm"]
    own = p.plan(sampler=p.noise_model.cfg.default_sampler,
                 num_steps=p.noise_model.cfg.default_steps)
    warm = p.plan(sampler="ragdp-warm", num_steps=2)
    obs = np.stack(wins[:2])
    first = p.act(obs, warm, [1, 2])
    np.testing.assert_allclose(first.chunks, p.act(obs, own, [1, 2]).chunks, atol=1e-6)
    assert first.starts == ["prior", "prior"] and first.row_nfe == [own.expected_nfe] * 2
    nxt = np.stack(wins[1:3])
    both = p.act(nxt, warm, [3, 4], previous=[first.previous[0], None], executed=[3, None])
    assert both.starts == ["warm", "prior"] and both.row_nfe == [2, own.expected_nfe]
    alone = p.act(nxt[:1], warm, [3], previous=[first.previous[0]], executed=[3])
    np.testing.assert_allclose(both.chunks[0], alone.chunks[0], atol=1e-5)
    np.testing.assert_allclose(both.chunks[1], p.act(nxt[1:], own, [4]).chunks[0], atol=1e-5)
    with pytest.raises(Exception, match="knowledge base"):
        p.plan(sampler="ragdp-sde")
