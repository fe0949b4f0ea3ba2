"""The U-Net presets and the noise models' schedules, preconditioning and training losses."""

import math

import numpy as np
import pytest
import torch
from diffusers import DDPMScheduler
from gmm import GaussianMixture, vp_epsilon_net

from ragdp.noise import VEConfig, VENoiseModel, VPConfig, VPNoiseModel, noise_model_from_dict
from ragdp.unet import ConditionalUnet1D, UNetConfig, count_parameters, preset_config


def test_paper_preset_has_the_diffusion_policy_parameter_count():
    # Square low-dim: obs 23 x T_o = 2 as global condition, 7-d actions
    net = ConditionalUnet1D(preset_config("paper", input_dim=7, cond_dim=46))
    assert count_parameters(net) == pytest.approx(65.9e6, rel=0.002)


@pytest.mark.parametrize("preset", ["cpu", "tiny"])
def test_presets_map_chunks_to_chunks_and_use_their_inputs(preset):
    torch.manual_seed(0)
    net = ConditionalUnet1D(preset_config(preset, input_dim=7, cond_dim=46)).eval()
    x, cond = torch.randn(3, 16, 7), torch.randn(3, 46)
    t = torch.tensor([1.0, 50.0, 99.0])
    y = net(x, t, cond)
    assert y.shape == x.shape
    assert not torch.allclose(y, net(x, t, cond + 1))
    assert not torch.allclose(y, net(x, t + 1, cond))
    # rows are independent of each other
    torch.testing.assert_close(y[1:2], net(x[1:2], t[1:2], cond[1:2]), rtol=1e-4, atol=1e-5)


def test_unet_config_round_trips_and_unknown_preset_is_refused():
    cfg = preset_config("cpu", 2, 36)
    assert UNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown network preset 'huge'"):
        preset_config("huge", 2, 36)


def test_vp_schedule_matches_diffusers_squaredcos_cap_v2():
    ours = VPNoiseModel(VPConfig())
    ref = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    torch.testing.assert_close(ours.alphas_cumprod.float(), ref.alphas_cumprod,
                               rtol=1e-5, atol=1e-7)
    assert ours.max_steps == 100
    # sigma_to_t inverts the grid and interpolates between it
    t = ours.sigma_to_t(ours.train_sigmas)
    torch.testing.assert_close(t, torch.arange(100, dtype=torch.float64))


def test_karras_schedule_and_edm_preconditioning():
    ve = VENoiseModel(VEConfig())
    s = ve.schedule(40)
    assert len(s) == 41 and s[-1] == 0
    assert float(s[0]) == pytest.approx(80) and float(s[-2]) == pytest.approx(0.002)
    assert (s[:-1] > s[1:]).all()
    sig = torch.tensor([0.01, 0.5, 10.0], dtype=torch.float64)
    c_skip, c_out, c_in, c_noise = ve.preconditioning(sig)
    # EDM's identities: unit-variance input and training target when x0 has std sigma_data
    torch.testing.assert_close(c_in**2 * (0.25 + sig**2), torch.ones(3, dtype=torch.float64))
    target_var = ((1 - c_skip) ** 2 * 0.25 + c_skip**2 * sig**2) / c_out**2
    torch.testing.assert_close(target_var, torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(c_noise, sig.log() / 4)


def test_noise_models_round_trip_through_their_dicts():
    for m in (VPNoiseModel(VPConfig(num_train_steps=50)), VENoiseModel(VEConfig(sigma_max=40))):
        back = noise_model_from_dict(m.to_dict())
        assert back.kind == m.kind and back.cfg == m.cfg
    with pytest.raises(ValueError, match="unknown noise model kind"):
        noise_model_from_dict({"kind": "flow"})


S = 0.3  # a single isotropic Gaussian target N(0, S^2 I): the optimal losses are closed-form
GAUSS = GaussianMixture([1.0], torch.zeros(1, 16, 7), [S])


def test_vp_loss_of_the_optimal_network_is_the_posterior_variance_of_eps():
    vp = VPNoiseModel(VPConfig(clip_sample=False))
    net = vp_epsilon_net(GAUSS, vp)
    g = torch.Generator().manual_seed(0)
    x0 = GAUSS.sample(20000, g).float()
    # every timestep in turn (the closed-form net takes one t per call), then the mean over t
    losses = []
    for t in range(100):
        abar = vp.alphas_cumprod[t]
        eps = torch.randn(x0.shape, generator=g)
        xt = abar.sqrt().float() * x0 + (1 - abar).sqrt().float() * eps
        losses.append(torch.mean((net(xt, torch.tensor([float(t)])) - eps) ** 2))
    expected = (vp.alphas_cumprod * S**2 / (vp.alphas_cumprod * S**2 + 1 - vp.alphas_cumprod))
    assert float(torch.stack(losses).mean()) == pytest.approx(float(expected.mean()), rel=0.02)


def test_edm_loss_of_the_optimal_denoiser_matches_its_expectation():
    ve = VENoiseModel(VEConfig())
    g = torch.Generator().manual_seed(1)
    x0 = GAUSS.sample(40000, g).float()

    def optimal(x_in, c_noise, cond):  # per-row sigma: the Gaussian's exact F
        sigma = torch.exp(4 * c_noise).view(-1, 1, 1).double()
        c_skip, c_out, c_in, _ = ve.preconditioning(sigma)
        x = x_in.double() / c_in
        return ((S**2 / (S**2 + sigma**2) * x - c_skip * x) / c_out).float()

    loss = float(ve.loss(optimal, x0, torch.zeros(len(x0), 1), g))
    # E_sigma[ weight(sigma) * S^2 sigma^2 / (S^2 + sigma^2) ] by Gauss-Hermite quadrature
    z, w = np.polynomial.hermite_e.hermegauss(80)
    sig = np.exp(-1.2 + 1.2 * z)
    weight = (sig**2 + 0.25) / (sig * 0.5) ** 2
    expected = float((w * weight * S**2 * sig**2 / (S**2 + sig**2)).sum() / math.sqrt(2 * math.pi))
    assert loss == pytest.approx(expected, rel=0.03)
