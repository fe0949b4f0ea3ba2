"""A Gaussian-mixture target whose denoiser is known in closed form, and the "networks" that
realise it for each noise model, so samplers can be checked without training anything."""

from __future__ import annotations

import math

import torch

from ragdp.noise import VENoiseModel, VPNoiseModel


class GaussianMixture:
    """Isotropic components N(mu_k, s_k^2 I) over samples shaped (B, *shape)."""

    def __init__(self, weights, means, stds):
        self.w = torch.as_tensor(weights, dtype=torch.float64)
        self.mu = torch.as_tensor(means, dtype=torch.float64)        # (K, *shape)
        self.s = torch.as_tensor(stds, dtype=torch.float64)          # (K,)
        self.shape = tuple(self.mu.shape[1:])

    @property
    def dim(self) -> int:
        return math.prod(self.shape)

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        k = torch.multinomial(self.w, n, replacement=True, generator=generator)
        eps = torch.randn((n, *self.shape), generator=generator, dtype=torch.float64)
        return self.mu[k] + self.s[k].view(-1, *[1] * len(self.shape)) * eps

    def responsibilities(self, x: torch.Tensor, sigma) -> torch.Tensor:
        """p(component k | x) for x = x0 + sigma * eps; (B, K)."""
        x = x.double().flatten(1)
        var = self.s**2 + torch.as_tensor(sigma, dtype=torch.float64) ** 2       # (K,)
        sq = ((x[:, None, :] - self.mu.flatten(1)[None]) ** 2).sum(-1)           # (B, K)
        logp = self.w.log() - 0.5 * self.dim * var.log() - sq / (2 * var)
        return torch.softmax(logp, dim=-1)

    def denoise(self, x: torch.Tensor, sigma) -> torch.Tensor:
        """E[x0 | x0 + sigma * eps = x], in the dtype of x."""
        sigma = torch.as_tensor(sigma, dtype=torch.float64)
        r = self.responsibilities(x, sigma)
        xf = x.double().flatten(1)
        mu = self.mu.flatten(1)
        gain = (self.s**2 / (self.s**2 + sigma**2))                              # (K,)
        means = mu[None] + gain[None, :, None] * (xf[:, None, :] - mu[None])     # (B, K, D)
        return (r[..., None] * means).sum(1).reshape(x.shape).to(x.dtype)

    def assign(self, x: torch.Tensor) -> torch.Tensor:
        """Index of the nearest component mean."""
        d = ((x.double().flatten(1)[:, None] - self.mu.flatten(1)[None]) ** 2).sum(-1)
        return d.argmin(-1)


def vp_epsilon_net(gmm: GaussianMixture, model: VPNoiseModel):
    """The exact epsilon-prediction network of a VP model for this target."""
    def net(x_vp: torch.Tensor, t: torch.Tensor, cond=None) -> torch.Tensor:
        t = torch.as_tensor(t).double().reshape(-1)[0]
        lo = int(t.floor().clamp(0, model.cfg.num_train_steps - 1))
        hi = min(lo + 1, model.cfg.num_train_steps - 1)
        w = float(t - lo)
        log_sigma = (1 - w) * model.train_sigmas[lo].log() + w * model.train_sigmas[hi].log()
        sigma = log_sigma.exp()
        x = x_vp.double() * torch.sqrt(1 + sigma**2)
        return ((x - gmm.denoise(x, sigma)) / sigma).to(x_vp.dtype)
    return net


def edm_net(gmm: GaussianMixture, model: VENoiseModel):
    """The exact preconditioned network F of an EDM model for this target."""
    def net(x_in: torch.Tensor, c_noise: torch.Tensor, cond=None) -> torch.Tensor:
        sigma = torch.exp(4 * torch.as_tensor(c_noise).double().reshape(-1)[0])
        c_skip, c_out, c_in, _ = model.preconditioning(sigma)
        x = x_in.double() / c_in
        return ((gmm.denoise(x, sigma) - c_skip * x) / c_out).to(x_in.dtype)
    return net


def sliced_wasserstein(a: torch.Tensor, b: torch.Tensor, n_proj: int = 64, seed: int = 0) -> float:
    """Sliced 1-Wasserstein distance between two equally sized sample sets."""
    a, b = a.double().flatten(1), b.double().flatten(1)
    g = torch.Generator().manual_seed(seed)
    dirs = torch.randn(a.shape[1], n_proj, generator=g, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=0, keepdim=True)
    pa, _ = torch.sort(a @ dirs, dim=0)
    pb, _ = torch.sort(b @ dirs, dim=0)
    return float((pa - pb).abs().mean())


def standard_mixture() -> GaussianMixture:
    """Three well separated 2-D modes inside [-1, 1]^2 with unequal weights."""
    return GaussianMixture(weights=[0.2, 0.5, 0.3],
                           means=[[-0.6, -0.4], [0.5, 0.5], [0.55, -0.6]],
                           stds=[0.08, 0.12, 0.1])
