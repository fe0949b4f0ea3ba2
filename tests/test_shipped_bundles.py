"""The bundles shipped in models/: they load (file hashes verified), fit the size limit, and every
policy answers with its default sampler and with RAGDP from the bundle's own knowledge base."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from envs.tasks import get_task
from ragdp.bundle import load_bundle

MODELS = Path(__file__).resolve().parent.parent / "models"
BUNDLES = sorted(p.parent for p in MODELS.glob("*/bundle.json"))
LIMIT = 64 * 2**20  # all shipped bundles together


def test_shipped_bundles_exist_and_fit_the_size_limit():
    assert {b.name for b in BUNDLES} >= {"square_ph", "pusht"}
    total = sum(f.stat().st_size for b in BUNDLES for f in b.rglob("*") if f.is_file())
    assert total <= LIMIT, f"shipped bundles take {total / 2**20:.1f} MiB > 64 MiB"


@pytest.mark.parametrize("path", BUNDLES, ids=lambda p: p.name)
def test_shipped_bundle_serves_its_task(path):
    torch.set_num_threads(1)
    b = load_bundle(path)
    task = get_task(b.manifest.task)
    assert path.name == task.name and b.manifest.action_dim == task.action_dim
    assert {"ddpm", "edm"} <= set(b.policies) and b.kb is not None and len(b.kb) > 1000
    h = b.manifest.horizons
    for name, policy in b.policies.items():
        # the middle of the fitted observation range, two steps
        mid = policy.obs_norm.unnormalize(np.zeros((1, policy.observation.dim), np.float32))
        obs = np.repeat(mid[:, None], h.n_obs_steps, axis=1)
        sampler = "ragdp-ve" if policy.noise_model.kind == "ve" else "ragdp-vp"
        default, ragdp = policy.plan(), policy.plan(sampler=sampler, leap_ratio=0.9)
        for plan in (default, ragdp):
            r1 = policy.act(obs, plan, seeds=[7])
            r2 = policy.act(obs, plan, seeds=[7])
            assert r1.actions.shape == (1, h.n_action_steps, task.action_dim), name
            assert np.isfinite(r1.actions).all(), name
            np.testing.assert_array_equal(r1.actions, r2.actions)  # seeded: reproducible
            assert r1.nfe == plan.expected_nfe, name
        plain = policy.plan(sampler=policy.noise_model.cfg.default_sampler)   # DDPM-100 / DPM++-40
        assert r1.retrieval is not None and ragdp.expected_nfe < plain.expected_nfe, name
        # every policy's default request (DDPM and EDM) is the measured <= 2 NFE start
        assert default.sampler == "ragdp-warm" and default.expected_nfe <= 2, name
