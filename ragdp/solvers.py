"""ODE/SDE solvers in sigma space, after k-diffusion.

Every solver is a short pure function of (denoiser, x, sigmas, noise): `x` is the start sample
in "VE coordinates" (x = x0 + sigma * eps), `sigmas` a decreasing 1-D tensor ending in 0,
`denoiser(x, sigma) -> x0` the model wrapped once by its noise model, so solvers never know
whether a VP (DDPM) or VE (EDM) network is behind it. Each returns the final sample and the
number of network evaluations (NFE) it spent.

In these coordinates DDIM is exactly the Euler step and DDPM's ancestral step with the
"fixed_small" posterior variance is exactly the eta=1 ancestral Euler step, evaluated on the
sigmas of the model's discrete timesteps (see tests/test_samplers_vs_diffusers.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(x (B, ...), sigma scalar tensor) -> x0 estimate (B, ...)."""


Callback = Callable[[int, torch.Tensor], None]
"""Called as callback(i, x) after step i with the new sample (for tracing trajectories)."""


class NoiseSource(Protocol):
    def __call__(self) -> torch.Tensor:
        """The next standard-normal draw, shaped like the sample."""


@dataclass
class SolverResult:
    x: torch.Tensor
    nfe: int


class _Counted:
    """Counts the denoiser evaluations a solver makes."""

    def __init__(self, denoiser: Denoiser):
        self.denoiser = denoiser
        self.calls = 0

    def __call__(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.denoiser(x, sigma)


def _derivative(x: torch.Tensor, denoised: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    return (x - denoised) / sigma


def euler(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor,
          noise: NoiseSource | None = None, callback: Callback | None = None) -> SolverResult:
    """Probability-flow Euler; on a VP model's timesteps this is DDIM (eta = 0)."""
    d = _Counted(denoiser)
    for i, (sigma, sigma_next) in enumerate(zip(sigmas[:-1], sigmas[1:])):
        x = x + _derivative(x, d(x, sigma), sigma) * (sigma_next - sigma)
        _report(callback, i, x)
    return SolverResult(x, d.calls)


def heun(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor,
         noise: NoiseSource | None = None, callback: Callback | None = None) -> SolverResult:
    """EDM's second-order Heun method; the final step to sigma = 0 is an Euler step."""
    d = _Counted(denoiser)
    for i, (sigma, sigma_next) in enumerate(zip(sigmas[:-1], sigmas[1:])):
        slope = _derivative(x, d(x, sigma), sigma)
        x_euler = x + slope * (sigma_next - sigma)
        if sigma_next == 0:
            x = x_euler
        else:
            slope_next = _derivative(x_euler, d(x_euler, sigma_next), sigma_next)
            x = x + (slope + slope_next) / 2 * (sigma_next - sigma)
        _report(callback, i, x)
    return SolverResult(x, d.calls)


def ancestral(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor,
              noise: NoiseSource | None = None, callback: Callback | None = None) -> SolverResult:
    """Ancestral sampling (eta = 1): deterministic step to sigma_down, then fresh noise of
    std sigma_up. On a VP model's timesteps this is DDPM with the fixed_small variance."""
    if noise is None:
        raise ValueError("the ancestral (DDPM) sampler needs a noise source")
    d = _Counted(denoiser)
    for i, (sigma, sigma_next) in enumerate(zip(sigmas[:-1], sigmas[1:])):
        denoised = d(x, sigma)
        sigma_up = torch.sqrt(sigma_next**2 * (sigma**2 - sigma_next**2) / sigma**2)
        sigma_down = torch.sqrt(sigma_next**2 - sigma_up**2)
        x = denoised + _derivative(x, denoised, sigma) * sigma_down
        if sigma_next > 0:
            x = x + noise() * sigma_up
        _report(callback, i, x)
    return SolverResult(x, d.calls)


def dpmpp_2m(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor,
             noise: NoiseSource | None = None, callback: Callback | None = None) -> SolverResult:
    """DPM-Solver++(2M), multistep second order in lambda = -log(sigma). The first step and the
    step to sigma = 0 are first order."""
    d = _Counted(denoiser)
    old_denoised, h_last = None, None
    for i, (sigma, sigma_next) in enumerate(zip(sigmas[:-1], sigmas[1:])):
        denoised = d(x, sigma)
        if sigma_next == 0:
            x = denoised
        else:
            h = torch.log(sigma) - torch.log(sigma_next)
            if old_denoised is None:
                corrected = denoised
            else:
                r = h_last / h
                corrected = (1 + 1 / (2 * r)) * denoised - (1 / (2 * r)) * old_denoised
            x = (sigma_next / sigma) * x - torch.expm1(-h) * corrected
            old_denoised, h_last = denoised, h
        _report(callback, i, x)
    return SolverResult(x, d.calls)


def ctm_jumps(denoiser, x: torch.Tensor, sigmas: torch.Tensor,
              noise: NoiseSource | None = None, callback: Callback | None = None) -> SolverResult:
    """Multistep sampling of a consistency-trajectory student: jump along the ODE from each
    sigma to the next with G(x, sigma, sigma_next) (CTM's deterministic gamma = 0 sampling).
    `denoiser` must offer `jump(x, t, s)`, as ragdp.noise.CTMJumper does."""
    if not hasattr(denoiser, "jump"):
        raise ValueError("the ctm sampler needs a CTM student (a denoiser with jump(x, t, s))")
    for i, (sigma, sigma_next) in enumerate(zip(sigmas[:-1], sigmas[1:])):
        x = denoiser.jump(x, sigma, sigma_next)
        _report(callback, i, x)
    return SolverResult(x, len(sigmas) - 1)


def _report(callback: Callback | None, i: int, x: torch.Tensor) -> None:
    if callback is not None:
        callback(i, x)


SOLVERS: dict[str, Callable[..., SolverResult]] = {
    "euler": euler,
    "heun": heun,
    "ancestral": ancestral,
    "dpmpp_2m": dpmpp_2m,
    "ctm": ctm_jumps,
}
