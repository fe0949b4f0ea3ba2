"""ragdp-sde (SDEdit from the retrieved chunk at start_sigma) and ragdp-warm (from the
previous call's chunk): their reductions to known cases, per-row seeds and sessions in a
batch, and sessions that stay with their client."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from test_service_support import flat, running, until, windows

from ragdp.bundle import load_bundle
from ragdp.noise import VENoiseModel, VPConfig, VPNoiseModel
from ragdp.sampling import PARTIAL_DEFAULTS, RowNoise, SamplingError, make_plan, run_plan
from ragdp.warm import Previous, guess
from ragdp_client import GrpcTransport, HttpTransport
from ragdp_wire import contract as c
from service.sessions import SessionStore

EDM = "square_ph-edm"


@pytest.fixture(scope="module", params=["edm", "ddpm"])
def edm(tiny_bundle, request):
    """Each policy of the tiny bundle: the partial starts run on EDM and DDPM models alike."""
    return load_bundle(tiny_bundle).policies[request.param]


@pytest.fixture(scope="module")
def wins(square_demos):
    return [flat(w) for w in windows(square_demos, 6)]


def _lowest(policy) -> float:
    """A start sigma just above the model's lowest (EDM 0.002, DDPM 100-step cosine 0.025)."""
    return policy.noise_model.sigma_min * 1.05


def _tolerance(policy) -> float:
    """How far one step from `_lowest` may move an (untrained) network's start: its noise."""
    return max(2e-2, 6 * _lowest(policy))


def test_the_partial_schedule_moves_at_every_step():
    model = VENoiseModel()
    for n in (1, 2, 5, 40):
        s = model.schedule_from(n, 0.7)
        assert len(s) == n + 1 and s[0] == 0.7 and s[-1] == 0 and (s[:-1] > s[1:]).all()
        # the n + 1 point Karras ramp from 0.7 to sigma_min, its sigma_min replaced by 0
        ramp = model._karras(n + 1, 0.7)
        assert np.array_equal(s[:-1], ramp[:-2])
        assert float(ramp[-2]) == pytest.approx(model.cfg.sigma_min)
    plan = make_plan(model, sampler="ragdp-sde", num_steps=3, start_sigma=0.7)
    assert plan.expected_nfe == 3 and plan.start_sigma == 0.7 and float(plan.sigmas[0]) == 0.7
    for bad, words in (({"start_sigma": 0.001}, "start_sigma must be in"),
                       ({"start_sigma": 81.0}, "start_sigma must be in"),
                       ({"leap_ratio": 0.5}, "not at a leap ratio"),
                       ({"retrieval_k": 0}, r"retrieval_k must be in \[1, 64\]")):
        with pytest.raises(SamplingError, match=words):
            make_plan(model, sampler="ragdp-sde", num_steps=1, **bad)
    with pytest.raises(SamplingError, match="start_sigma and retrieval_k do not apply"):
        make_plan(model, sampler="dpmpp", num_steps=4, start_sigma=1.0)


def test_the_partial_schedule_of_a_ddpm_model_stays_in_its_trained_range():
    model = VPNoiseModel()                       # 100 cosine steps: sigma 0.025 .. 2029
    lo, hi = model.sigma_min, model.sigma_max
    assert lo == pytest.approx(float(model.train_sigmas[0])) and hi > 2000
    for n, s in ((1, 0.5), (2, 2.0), (4, 2.0), (10, hi)):
        sig = model.schedule_from(n, s)
        assert len(sig) == n + 1 and sig[0] == s and sig[-1] == 0 and (sig[:-1] > sig[1:]).all()
        assert (sig[:-1] > lo).all()
        t = model.sigma_to_t(sig[:-1])          # fractional timesteps, inside [0, T - 1]
        assert ((t >= 0) & (t <= 99)).all() and (t[:-1] > t[1:]).all()
    # on the trained grid the timestep is the trained one, between two it is in between
    assert float(model.sigma_to_t(model.train_sigmas[70])) == pytest.approx(70, abs=1e-9)
    mid = (model.train_sigmas[70] * model.train_sigmas[71]).sqrt()
    assert float(model.sigma_to_t(mid)) == pytest.approx(70.5, abs=1e-9)
    for bad in (lo, lo / 2, hi * 1.01):
        with pytest.raises(SamplingError, match="start_sigma must be in"):
            make_plan(model, sampler="ragdp-sde", num_steps=1, start_sigma=bad)
    for sampler in ("ragdp-sde", "ragdp-warm"):
        plan = make_plan(model, sampler=sampler)
        assert (plan.num_steps, plan.start_sigma, plan.base) == (*PARTIAL_DEFAULTS["vp"],
                                                                 "dpmpp")
        assert plan.warm == (sampler == "ragdp-warm") and plan.expected_nfe == plan.num_steps
        with pytest.raises(SamplingError, match="valid: ddpm, ddim, dpmpp"):
            make_plan(model, sampler=sampler, num_steps=2, base="heun")
    # a low-beta linear model tops out below the default start: its default starts at the top
    short = VPNoiseModel(VPConfig(beta_schedule="linear", beta_end=0.002))
    assert short.sigma_max < PARTIAL_DEFAULTS["vp"][1]
    assert make_plan(short, sampler="ragdp-sde").start_sigma == short.sigma_max
    with pytest.raises(SamplingError, match="unknown sampler 'ragdp-auto'"):   # removed
        make_plan(model, sampler="ragdp-auto")


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
@pytest.mark.parametrize("steps", [1, 2])
def test_one_gaussian_partial_start_is_the_closed_form_posterior_mean(prediction, steps):
    """Data N(mu, s^2 I), whose exact denoiser is mu + s^2 / (s^2 + sigma^2) (x - mu): ragdp-sde
    on a DDPM model (epsilon or sample prediction, fractional timesteps) from a chunk returns,
    in 1 step, the posterior mean of the noised chunk, and in 2 DDIM steps the Euler chain on
    that denoiser over the plan's sigmas."""
    import torch
    from gmm import GaussianMixture, vp_epsilon_net
    mu, sd, shape = 0.3, 0.2, (16, 2)
    g1 = GaussianMixture([1.0], torch.full((1, *shape), mu), [sd])
    model = VPNoiseModel(VPConfig(clip_sample=False, prediction_type=prediction))
    eps_net = vp_epsilon_net(g1, model)
    if prediction == "epsilon":
        net = eps_net
    else:
        def net(x_vp, t, cond=None):
            s = (model.train_sigmas.log()[int(t.floor())] * (1 - (t - t.floor())) +
                 model.train_sigmas.log()[min(int(t.floor()) + 1, 99)] * (t - t.floor())).exp()
            return x_vp * torch.sqrt(1 + s**2) - s * eps_net(x_vp, t)
    chunk = torch.full((1, *shape), -0.1, dtype=torch.float64)
    plan = make_plan(model, sampler="ragdp-sde", num_steps=steps, start_sigma=1.5, base="ddim")
    out = run_plan(plan, model, model.denoiser(net, torch.zeros(1, 1)),
                   RowNoise([3], shape, dtype=torch.float64), retrieved=chunk).x
    eps = torch.randn(shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    x = chunk + 1.5 * eps
    sig = plan.sigmas.tolist()
    for a, b in zip(sig[:-1], sig[1:]):         # Euler (= DDIM) on the exact denoiser
        d = mu + sd**2 / (sd**2 + a**2) * (x - mu)
        x = x + (x - d) / a * (b - a)
    if steps == 1:                              # one step is the posterior mean itself
        torch.testing.assert_close(x, mu + sd**2 / (sd**2 + 1.5**2) * (chunk + 1.5 * eps - mu))
    torch.testing.assert_close(out, x, rtol=1e-5, atol=1e-6)


def test_sde_from_sigma_max_with_a_zero_chunk_is_sampling_from_the_prior(edm, wins):
    """SDEdit of a zero chunk from sigma_max is the plain solver from pure noise on the same
    sigmas."""
    import dataclasses
    obs = np.stack(wins[:3])
    sde_plan = edm.plan(sampler="ragdp-sde", num_steps=5, start_sigma=edm.noise_model.sigma_max)
    values = edm.kb.values
    try:
        edm.kb.values = np.zeros_like(values)
        sde = edm.act(obs, sde_plan, [1, 2, 3])
    finally:
        edm.kb.values = values
    prior = dataclasses.replace(edm.plan(sampler="dpmpp", num_steps=5), sigmas=sde_plan.sigmas)
    plain = edm.act(obs, prior, [1, 2, 3])
    # (on a DDPM model the prior is N(0, 1 + sigma_max^2): 1 + 2e-7 times sigma_max's noise)
    np.testing.assert_allclose(sde.chunks, plain.chunks, atol=1e-5)


def test_almost_no_start_noise_returns_the_start_chunk(edm, wins):
    obs = np.stack(wins[:2])
    r = edm.act(obs, edm.plan(sampler="ragdp-sde", num_steps=1, start_sigma=_lowest(edm)), [4, 5])
    retrieved = edm.kb.retrieve(edm.quat.apply(obs) if edm.quat else obs).chunks[:, 0]
    np.testing.assert_allclose(r.chunks, edm.action_norm.unnormalize(retrieved),
                               atol=_tolerance(edm))


def test_top_k_blends_the_nearest_chunks_by_distance(edm, wins):
    from ragdp.sampling import blend
    chunks = np.stack([np.full((1, 2), v, np.float32) for v in (0.0, 1.0, 5.0)])[None]
    d = np.array([[0.0, 0.0, 50.0]])
    out = blend(chunks, d, np.array([[True, True, True]]))
    np.testing.assert_allclose(out, 0.5, atol=1e-9)        # the far one has ~no weight
    out = blend(chunks, d, np.array([[True, False, True]]))
    np.testing.assert_allclose(out, 0.0, atol=1e-9)        # a neighbour not found: no weight
    r = edm.act(np.stack(wins[:2]),
                edm.plan(sampler="ragdp-sde", num_steps=1, start_sigma=0.5, retrieval_k=4),
                [0, 1])
    assert np.isfinite(r.chunks).all() and r.starts == ["retrieved"] * 2


def test_warm_start_shifts_the_previous_chunk_and_fills_from_retrieval(edm, wins):
    prev, retrieved = np.arange(16.0)[:, None].repeat(7, 1), -np.ones((16, 7))
    g = guess(prev, retrieved, 8)
    np.testing.assert_array_equal(g[:8], prev[8:])
    np.testing.assert_array_equal(g[8:], retrieved[8:])
    plan = edm.plan(sampler="ragdp-warm", num_steps=1, start_sigma=0.5)
    first = edm.act(np.stack(wins[:2]), plan, [7, 8])
    assert first.starts == ["retrieved", "retrieved"]
    # row 0 continues its episode, row 1 has no previous chunk: each equals its request alone
    nxt = np.stack(wins[1:3])
    both = edm.act(nxt, plan, [9, 10], previous=[first.previous[0], None])
    assert both.starts == ["warm", "retrieved"]
    alone0 = edm.act(nxt[:1], plan, [9], previous=[first.previous[0]])
    alone1 = edm.act(nxt[1:], plan, [10])
    np.testing.assert_allclose(both.chunks[0], alone0.chunks[0], atol=1e-5)
    np.testing.assert_allclose(both.chunks[1], alone1.chunks[0], atol=1e-5)
    assert not np.allclose(both.chunks[0], edm.act(nxt[:1], plan, [9]).chunks[0], atol=1e-4)
    # with almost no noise the warm start returns the shifted previous chunk
    low = edm.plan(sampler="ragdp-warm", num_steps=1, start_sigma=_lowest(edm))
    r = edm.act(nxt[:1], low, [9], previous=[first.previous[0]])
    np.testing.assert_allclose(r.chunks[0][:8], edm.action_norm.unnormalize(
        first.previous[0].chunk[8:]), atol=_tolerance(edm))


def test_the_warm_start_shifts_by_the_steps_actually_executed(edm, wins):
    """choose_start continues from the previous chunk shifted by what the robot executed since
    (3 or 5 steps here), not by a fixed T_a; unset, by T_a."""
    from ragdp.sampling import choose_start
    plan = edm.plan(sampler="ragdp-warm", num_steps=1, start_sigma=0.5)
    first = edm.act(np.stack(wins[:2]), plan, [7, 8])
    obs = np.stack(wins[1:3])
    obs = edm.quat.apply(obs) if edm.quat is not None else obs
    retrieved = edm.kb.retrieve(obs).chunks[:, 0]
    T_a = edm.horizons.n_action_steps
    for executed in ([3, 5], [None, None]):
        start = choose_start(plan, edm.kb, obs, first.previous, executed, float("inf"), T_a)
        assert start.kinds == ["warm", "warm"]
        for i, n in enumerate(executed):
            np.testing.assert_array_equal(start.chunks[i], guess(
                first.previous[i].chunk, retrieved[i], T_a if n is None else n))
    # the same through Policy.act, with almost no noise: the shifted chunk comes back
    low = edm.plan(sampler="ragdp-warm", num_steps=1, start_sigma=_lowest(edm))
    r = edm.act(obs[:1], low, [9], previous=[first.previous[0]], executed=[3])
    np.testing.assert_allclose(r.chunks[0][:-3], edm.action_norm.unnormalize(
        first.previous[0].chunk[3:]), atol=_tolerance(edm))


def test_a_jump_in_the_observation_is_a_new_episode(edm, wins):
    plan = edm.plan(sampler="ragdp-warm", num_steps=1, start_sigma=0.5)
    first = edm.act(np.stack(wins[:1]), plan, [1])
    far = Previous(first.previous[0].chunk, first.previous[0].key + 10 * edm.jump_limit)
    r = edm.act(np.stack(wins[1:2]), plan, [2], previous=[far])
    assert r.starts == ["retrieved"]


def test_session_store_is_bounded_and_expires():
    store = SessionStore(capacity=2, ttl_s=0.2)
    p = Previous(np.zeros((16, 7), np.float32), np.zeros(46, np.float32))
    a, b, cc = (SessionStore.key(s, "pol") for s in "abc")
    store.put(a, p)
    store.put(b, p)
    store.put(cc, p)
    assert store.get(a) is None and store.get(b) is p and len(store) == 2
    # get() does not refresh a session: polling it sees b expire
    until(lambda: store.get(b) is None, timeout=10, what="the session to expire")
    assert SessionStore.key("a", "pol", "key-1") != SessionStore.key("a", "pol", "key-2")
    assert SessionStore.key("a", "p1") != SessionStore.key("a", "p2")


def _warm(session, obs, seed, reset=False, **kw):
    return {"policy": EDM, "sampler": "ragdp-warm", "start_sigma": 0.5, "num_steps": 1,
            "session": session, "seed": seed, "reset": reset, "observation": obs.tolist(), **kw}


def test_sessions_over_http_stay_with_their_client(tiny_bundle, wins):
    with running(tiny_bundle, max_batch=8) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=30) as cl:
        post = lambda body: cl.post("/act", json=body).json()  # noqa: E731
        assert post(_warm("robot-a", wins[0], 1, reset=True))["start"] == "retrieved"
        assert post(_warm("robot-a", wins[1], 2))["start"] == "warm"
        # another robot's session has no previous chunk, whatever robot-a did
        assert post(_warm("robot-b", wins[1], 3))["start"] == "retrieved"
        # the same id on another policy is another session
        other = post({**_warm("robot-a", wins[1], 2), "policy": "square_ph-ddpm",
                      "sampler": "ragdp-vp", "start_sigma": None, "num_steps": 10,
                      "leap_ratio": 0.5})
        assert other["start"] == "retrieved"
        # reset starts a new episode
        assert post(_warm("robot-a", wins[2], 4, reset=True))["start"] == "retrieved"
        assert post(_warm("robot-a", wins[3], 5))["start"] == "warm"
        # two sessions continuing from the same window each start from their own chunk
        a = post(_warm("robot-a", wins[4], 6))
        b = post(_warm("robot-b", wins[4], 7))
        assert a["start"] == b["start"] == "warm"
        assert not np.allclose(a["actions"], b["actions"], atol=1e-4)


def test_a_grpc_stream_is_a_session_and_act_takes_one(tiny_bundle, wins):
    from ragdp_wire.v1 import policy_pb2_grpc
    from ragdp_wire.wire import to_message
    with running(tiny_bundle) as srv:
        import grpc
        ch = grpc.insecure_channel(srv.grpc_target)
        stub = policy_pb2_grpc.PolicyServiceStub(ch)
        first = to_message(c.ActRequest(observation=wins[0], policy=EDM, sampler="ragdp-warm",
                                        start_sigma=0.5, num_steps=1, seed=3))
        rest = [to_message(c.ActRequest(observation=w)) for w in wins[1:4]]
        replies = list(stub.StreamAct(iter([first, *rest]), timeout=30))
        assert [r.start for r in replies] == ["retrieved", "warm", "warm", "warm"]
        assert [r.seed for r in replies] == [3, 4, 5, 6]
        ch.close()
        # the same requests over HTTP, as one session: the same answers
        http = HttpTransport(srv.http_url)
        grpc_t = GrpcTransport(srv.grpc_target)
        for t in (http, grpc_t):
            outs = [t.act(c.ActRequest(observation=w, policy=EDM, sampler="ragdp-warm",
                                       start_sigma=0.5, num_steps=1, seed=3 + i,
                                       session=f"s-{id(t)}", reset=i == 0))
                    for i, w in enumerate(wins[:4])]
            for o, r in zip(outs, replies):
                np.testing.assert_allclose(o.actions, np.asarray(r.actions.data).reshape(8, 7),
                                           atol=1e-5)
            t.close()


