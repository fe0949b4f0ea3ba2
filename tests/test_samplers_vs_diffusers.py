"""Our sigma-space samplers against diffusers' schedulers, driven by the same closed-form
model and the same noise: the trajectories agree to float tolerance."""

import pytest
import torch
from diffusers import (
    DDIMScheduler,
    DDPMScheduler,
    DPMSolverMultistepScheduler,
    EDMDPMSolverMultistepScheduler,
)
from gmm import GaussianMixture, edm_net, vp_epsilon_net

from ragdp.noise import VEConfig, VENoiseModel, VPConfig, VPNoiseModel
from ragdp.sampling import RowNoise, make_plan, run_plan

SHAPE = (16, 2)  # an action-chunk-like sample
GMM = GaussianMixture(weights=[0.3, 0.7],
                      means=torch.stack([torch.full(SHAPE, -0.4),
                                         torch.linspace(-0.5, 0.6, 32).reshape(SHAPE)]),
                      stds=[0.15, 0.2])
# diffusers keeps its schedule in float32, so trajectories agree to float32 precision.
VP_KW = dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
             prediction_type="epsilon", timestep_spacing="trailing")


def _ours(model, net, sampler, steps, seed):
    """Our run for one row; returns the trajectory in VP or VE coordinates like diffusers."""
    plan = make_plan(model, sampler=sampler, num_steps=steps)
    traj = []
    sig = plan.sigmas.double()

    def record(i, x):
        s = sig[i + 1]
        traj.append(x.double() / torch.sqrt(1 + s**2) if model.kind == "vp" else x.double())

    run_plan(plan, model, model.denoiser(net, torch.zeros(1, 1)),
             RowNoise([seed], SHAPE, dtype=torch.float64), callback=record)
    return torch.stack(traj)


def _diffusers_vp(scheduler, net, steps, seed, **step_kw):
    scheduler.set_timesteps(steps)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn((1, *SHAPE), generator=g, dtype=torch.float64)
    traj = []
    for t in scheduler.timesteps:
        eps = net(x, torch.tensor([float(t)]))
        x = scheduler.step(eps, t, x, generator=g, **step_kw).prev_sample
        traj.append(x)
    return torch.stack(traj)


@pytest.mark.parametrize("steps", [100, 10, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_ddpm_matches_diffusers(steps, seed):
    model = VPNoiseModel(VPConfig(clip_sample=True))
    net = vp_epsilon_net(GMM, model)
    ref = _diffusers_vp(DDPMScheduler(**VP_KW, clip_sample=True, variance_type="fixed_small"),
                        net, steps, seed)
    ours = _ours(model, net, "ddpm", steps, seed)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=2e-5)


# diffusers' DDIM steps to t - T // n rather than to the next listed timestep, so the two agree
# only where n divides T.
@pytest.mark.parametrize("steps", [100, 10, 4])
def test_ddim_matches_diffusers(steps):
    model = VPNoiseModel(VPConfig(clip_sample=True))
    net = vp_epsilon_net(GMM, model)
    ref = _diffusers_vp(DDIMScheduler(**VP_KW, clip_sample=True, set_alpha_to_one=True),
                        net, steps, 3, eta=0.0, use_clipped_model_output=True)
    torch.testing.assert_close(_ours(model, net, "ddim", steps, 3), ref, rtol=1e-4, atol=2e-5)


@pytest.mark.parametrize("steps", [100, 20, 5])
def test_vp_dpmpp_matches_diffusers(steps):
    model = VPNoiseModel(VPConfig(clip_sample=False))
    net = vp_epsilon_net(GMM, model)
    sched = DPMSolverMultistepScheduler(**VP_KW, algorithm_type="dpmsolver++", solver_order=2,
                                        lower_order_final=False, final_sigmas_type="zero")
    ref = _diffusers_vp(sched, net, steps, 4)
    torch.testing.assert_close(_ours(model, net, "dpmpp", steps, 4), ref, rtol=1e-4, atol=2e-5)


@pytest.mark.parametrize("steps", [40, 10, 4])
def test_edm_dpmpp_matches_diffusers(steps):
    model = VENoiseModel(VEConfig())
    net = edm_net(GMM, model)
    sched = EDMDPMSolverMultistepScheduler(sigma_min=0.002, sigma_max=80.0, sigma_data=0.5,
                                           sigma_schedule="karras", rho=7.0, solver_order=2,
                                           algorithm_type="dpmsolver++", lower_order_final=False,
                                           final_sigmas_type="zero", prediction_type="epsilon")
    sched.set_timesteps(steps)
    g = torch.Generator().manual_seed(5)
    x = torch.randn((1, *SHAPE), generator=g, dtype=torch.float64) * sched.sigmas[0].double()
    traj = []
    for i, t in enumerate(sched.timesteps):
        sigma = sched.sigmas[i].double()
        denoised = GMM.denoise(x, sigma)
        c_skip, c_out, _, _ = model.preconditioning(sigma)
        x = sched.step((denoised - c_skip * x) / c_out, t, x).prev_sample
        traj.append(x)
    ref = torch.stack(traj)
    torch.testing.assert_close(_ours(model, net, "dpmpp", steps, 5), ref, rtol=1e-4, atol=2e-5)


def vp_sample_net(gmm: GaussianMixture, model: VPNoiseModel):
    """The exact sample-prediction (x0) network of a VP model for this target."""
    eps_net = vp_epsilon_net(gmm, model)

    def net(x_vp, t, cond=None):
        sigma = model.train_sigmas.log()
        tt = torch.as_tensor(t).double().reshape(-1)[0]
        lo = int(tt.floor().clamp(0, model.cfg.num_train_steps - 1))
        hi = min(lo + 1, model.cfg.num_train_steps - 1)
        s = ((1 - (tt - lo)) * sigma[lo] + (tt - lo) * sigma[hi]).exp()
        x = x_vp.double() * torch.sqrt(1 + s**2)
        return (x - s * eps_net(x_vp, t).double()).to(x_vp.dtype)
    return net


# ragdp-sde / ragdp-warm on a DDPM model: SDEdit from a chunk at start_sigma on a Karras ramp
# whose network inputs are fractional timesteps, which is what diffusers' EulerDiscreteScheduler
# does with custom sigmas (img2img's add_noise = chunk + sigma * noise, x / sqrt(1 + sigma^2)
# into the network, log-sigma interpolated timesteps).
@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
@pytest.mark.parametrize("steps,start_sigma", [(1, 0.5), (2, 2.0), (4, 2.0), (3, 0.9)])
def test_vp_partial_start_matches_diffusers_euler(prediction, steps, start_sigma):
    from diffusers import EulerDiscreteScheduler
    model = VPNoiseModel(VPConfig(clip_sample=False, prediction_type=prediction))
    net = (vp_epsilon_net if prediction == "epsilon" else vp_sample_net)(GMM, model)
    chunk = GMM.mu[1][None].double() + 0.05
    plan = make_plan(model, sampler="ragdp-sde", num_steps=steps, start_sigma=start_sigma,
                     base="ddim")
    assert plan.expected_nfe == steps and float(plan.sigmas[0]) == start_sigma
    traj = []
    run_plan(plan, model, model.denoiser(net, torch.zeros(1, 1)),
             RowNoise([6], SHAPE, dtype=torch.float64), retrieved=chunk,
             callback=lambda i, x: traj.append(x.double()))
    sched = EulerDiscreteScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                                   prediction_type=prediction)
    sched.set_timesteps(sigmas=plan.sigmas.tolist())
    g = torch.Generator().manual_seed(6)
    x = chunk + torch.randn((1, *SHAPE), generator=g, dtype=torch.float64) * float(
        sched.sigmas[0])
    ref = []
    for t in sched.timesteps:
        out = net(sched.scale_model_input(x, t), torch.tensor([float(t)]))
        x = sched.step(out, t, x).prev_sample
        ref.append(x)
    torch.testing.assert_close(torch.stack(traj), torch.stack(ref), rtol=1e-4, atol=2e-5)
