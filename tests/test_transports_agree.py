"""One contract, two transports: the same requests (every sampler of every policy of both
shipped bundles, the same seeds) over HTTP and gRPC decode to identical answers, and the
HTTP listing equals gRPC ListPolicies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_service_support import comparable, running

from ragdp.bundle import read_manifest
from ragdp.normalize import Normalizer
from ragdp_client import GrpcTransport, HttpTransport
from ragdp_wire import contract as c

ROOT = Path(__file__).resolve().parents[1]
BUNDLES = [ROOT / "models" / "square_ph", ROOT / "models" / "pusht"]


@pytest.fixture(scope="module")
def server():
    with running(BUNDLES[0], bundles_extra=BUNDLES[1:]) as srv:
        yield srv


@pytest.fixture(scope="module")
def transports(server):
    http, grpc = HttpTransport(server.http_url), GrpcTransport(server.grpc_target)
    yield http, grpc
    http.close()
    grpc.close()


def in_range_windows(bundle: Path, n: int, seed: int) -> np.ndarray:
    """Observation windows spread over the training range (the min-max normaliser's [-1, 1])."""
    m = read_manifest(bundle)
    norm = Normalizer.from_dict(m.normalizers["obs"])
    u = np.random.default_rng(seed).uniform(-1, 1, (n, m.horizons.n_obs_steps, norm.dim))
    return (u / norm.scale + norm.offset).astype(np.float32)


def test_listing_is_the_same_on_both_transports(transports):
    http, grpc = transports
    assert http.policies() == grpc.policies()
    names = {p.name for p in http.policies()}
    assert names == {"square_ph-ddpm", "square_ph-edm", "pusht-ddpm", "pusht-edm"}


def test_every_sampler_answers_identically(transports):
    http, grpc = transports
    checked = 0
    for info in http.policies():
        bundle = Path(info.bundle)
        obs = in_range_windows(bundle, 2, seed=len(info.name))
        for sampler in info.samplers:
            d = info.sampler_defaults[sampler]
            steps = d.num_steps if sampler.startswith("ragdp") else min(d.num_steps, 8)
            for i, window in enumerate(obs):
                req = c.ActRequest(observation=window, policy=info.name, sampler=sampler,
                                   num_steps=steps, seed=1000 + i, return_chunk=True)
                a, b = http.act(req), grpc.act(req)
                assert comparable(a) == comparable(b), (info.name, sampler)
                assert a.actions.dtype == np.float32 and np.isfinite(a.chunk).all()
                assert a.retrieval is not None if sampler.startswith("ragdp") else \
                    a.retrieval is None
                checked += 1
        # the keyed form and the default request, too
        keys = info.observation_keys
        cut = np.cumsum([0] + [info.observation_dims[k] for k in keys])
        keyed = {k: obs[0][:, cut[j]:cut[j + 1]] for j, k in enumerate(keys)}
        req = c.ActRequest(observation=keyed, policy=info.name, seed=7)
        a, b = http.act(req), grpc.act(req)
        assert comparable(a) == comparable(b)
        assert (a.sampler, a.num_steps, a.nfe) == (info.defaults.sampler,
                                                   info.defaults.num_steps, info.defaults.nfe)
    assert checked == 2 * sum(len(p.samplers) for p in http.policies())


def test_a_request_without_policy_runs_the_server_default(transports):
    http, grpc = transports
    default = next(p for p in http.policies() if p.is_default and p.task == "square_ph")
    assert default.name == "square_ph-edm" and default.defaults.sampler == "ragdp-warm"
    assert (default.defaults.num_steps, default.defaults.start_sigma) == (2, 2.0)
    obs = in_range_windows(BUNDLES[0], 1, seed=3)[0]
    a = http.act(c.ActRequest(observation=obs, seed=5))
    b = grpc.act(c.ActRequest(observation=obs, seed=5))
    assert a.policy == b.policy == "square_ph-edm" and comparable(a) == comparable(b)
