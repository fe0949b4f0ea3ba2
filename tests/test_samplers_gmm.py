"""Samplers against a Gaussian-mixture target with a closed-form denoiser."""

import pytest
import torch
from gmm import edm_net, sliced_wasserstein, standard_mixture, vp_epsilon_net

from ragdp.noise import VEConfig, VENoiseModel, VPConfig, VPNoiseModel
from ragdp.sampling import RowNoise, make_plan, run_plan

N = 3000
GMM = standard_mixture()


class BatchNoise:
    """One generator for the whole batch: fast, and enough for distribution checks."""

    def __init__(self, seed):
        self.g = torch.Generator().manual_seed(seed)

    def __call__(self):
        return torch.randn((N, *GMM.shape), generator=self.g, dtype=torch.float64)


def _sample(model, net, sampler, steps, seed=0, **kw):
    plan = make_plan(model, sampler=sampler, num_steps=steps, **kw)
    cond = torch.zeros(N, 1)
    noise = BatchNoise(seed)
    out = run_plan(plan, model, model.denoiser(net, cond), noise)
    assert out.nfe == plan.expected_nfe
    return out.x


VP = VPNoiseModel(VPConfig(clip_sample=True))
# "Many steps" for VP means a 1000-step model: at T = 100 DDPM's fixed_small posterior variance
# still shrinks these narrow modes by ~15 % (diffusers' DDPM does the same, see
# test_samplers_vs_diffusers.py), and DDIM's by ~8 %.
VP1000 = VPNoiseModel(VPConfig(num_train_steps=1000, clip_sample=True))
VE = VENoiseModel(VEConfig())
CASES = [
    (VP1000, vp_epsilon_net(GMM, VP1000), "ddpm", 1000),
    (VP1000, vp_epsilon_net(GMM, VP1000), "ddim", 1000),
    (VP1000, vp_epsilon_net(GMM, VP1000), "dpmpp", 1000),
    (VE, edm_net(GMM, VE), "euler", 100),
    (VE, edm_net(GMM, VE), "heun", 40),
    (VE, edm_net(GMM, VE), "dpmpp", 40),
]


@pytest.mark.parametrize("model,net,sampler,steps", CASES,
                         ids=[f"{m.kind}-{s}-{n}" for m, _, s, n in CASES])
def test_many_steps_reproduce_the_target(model, net, sampler, steps):
    x = _sample(model, net, sampler, steps)
    k = GMM.assign(x)
    # mode weights: binomial std at N=3000 is <= 0.0092, allow ~3.5 std
    weights = torch.bincount(k, minlength=3).double() / N
    assert torch.allclose(weights, GMM.w, atol=0.032), weights
    for j in range(3):
        xs = x[k == j].double()
        # per-mode moments: mean within 0.02, std within 12 % of the component's
        assert torch.allclose(xs.mean(0), GMM.mu[j], atol=0.02), (j, xs.mean(0))
        assert torch.allclose(xs.std(0), GMM.s[j].expand(2), rtol=0.12), (j, xs.std(0))


def test_few_steps_dpmpp_beats_ddim_beats_ddpm():
    """Sliced Wasserstein distance to exact target samples at 5 steps (the metric's own floor,
    exact samples against exact samples, is ~0.007 here)."""
    target = GMM.sample(N, torch.Generator().manual_seed(123))
    net = vp_epsilon_net(GMM, VP)
    dist = {s: sliced_wasserstein(_sample(VP, net, s, 5), target)
            for s in ("ddpm", "ddim", "dpmpp")}
    assert dist["dpmpp"] < dist["ddim"] < dist["ddpm"], dist
    # and every solver gets closer with more steps
    for s in dist:
        assert sliced_wasserstein(_sample(VP, net, s, 20), target) < dist[s], s


def test_few_steps_edm_dpmpp_beats_euler():
    target = GMM.sample(N, torch.Generator().manual_seed(123))
    net = edm_net(GMM, VE)
    d_euler = sliced_wasserstein(_sample(VE, net, "euler", 4), target)
    d_dpmpp = sliced_wasserstein(_sample(VE, net, "dpmpp", 4), target)
    assert d_dpmpp < d_euler, (d_dpmpp, d_euler)


def test_same_seed_same_output_and_rows_independent_of_batch():
    """RowNoise: every row has its own generator, so a row's result does not depend on the
    batch it runs in."""
    net = vp_epsilon_net(GMM, VP)
    plan = make_plan(VP, sampler="ddpm", num_steps=20)
    def run(seeds):
        cond = torch.zeros(len(seeds), 1)
        return run_plan(plan, VP, VP.denoiser(net, cond),
                        RowNoise(seeds, GMM.shape, dtype=torch.float64)).x
    a = run([5, 6, 7])
    assert torch.equal(a, run([5, 6, 7]))
    assert torch.allclose(a[1:2], run([6]), atol=1e-12)
    assert not torch.allclose(a[0], a[1])
