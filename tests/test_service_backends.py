"""The server on its default backend (`auto`: per batch bucket the fastest engine that builds
and matches eager), against the eager reference: the same answers, to float tolerance."""

from __future__ import annotations

import numpy as np
import pytest
from test_service_support import flat, running, windows

from ragdp_client import HttpTransport
from ragdp_wire import contract as c


@pytest.mark.slow
def test_auto_backend_serves_the_eager_answers(tiny_bundle, square_demos, tmp_path):
    obs = [flat(w) for w in windows(square_demos, 3)]
    answers = {}
    for backend in ("eager", "auto"):
        with running(tiny_bundle, backend=backend, cache_dir=tmp_path / "cache") as srv:
            client = HttpTransport(srv.http_url)
            # the listing says what runs each policy's network (running() waits for engines)
            assert {p.engine for p in client.policies()} == \
                {"eager" if backend == "eager" else "ready"}
            answers[backend] = [
                client.act(c.ActRequest(observation=o, policy=p, sampler=s, seed=i))
                for i, o in enumerate(obs)
                for p, s in (("square_ph-edm", "ragdp-ve"), ("square_ph-edm", "dpmpp"),
                             ("square_ph-ddpm", "ddim"), ("square_ph-ddpm", "ddpm"))]
            client.close()
    assert any((tmp_path / "cache").iterdir())             # exports / measurements cached
    for a, b in zip(answers["eager"], answers["auto"]):
        assert (a.sampler, a.nfe, a.retrieval) == (b.sampler, b.nfe, b.retrieval)
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-4)


@pytest.mark.slow
def test_fast_start_serves_at_once_and_swaps_the_engines_in(tiny_bundle, square_demos, tmp_path):
    import httpx
    obs = flat(windows(square_demos, 1)[0])
    req = c.ActRequest(observation=obs, policy="square_ph-edm", sampler="dpmpp", seed=5)
    with running(tiny_bundle, backend="auto", cache_dir=tmp_path / "cache", ready=False) as srv:
        srv.wait_ready(engines=False)               # ready on the eager network
        first = httpx.get(f"{srv.http_url}/readyz").json()
        assert first["status"] == "ready" and first["engines"] in ("building", "ready")
        client = HttpTransport(srv.http_url)
        assert {p.engine for p in client.policies()} <= {"building", "ready"}
        early = client.act(req)
        srv.wait_ready()                            # and now on the built engines
        assert httpx.get(f"{srv.http_url}/readyz").json()["engines"] == "ready"
        assert {p.engine for p in client.policies()} == {"ready"}
        late = client.act(req)
        client.close()
        kinds = {e.policy.backend.describe()["kind"] for e in srv.service.registry.entries()}
    assert kinds != {"eager"}
    np.testing.assert_allclose(early.actions, late.actions, atol=1e-4)
