"""Noise models: VP (DDPM, epsilon or sample prediction) and VE (EDM, preconditioned sample
prediction).

Both expose the same surface, so samplers, RAGDP and training never branch on the model kind:

- `schedule(n)`: the decreasing sigmas of an n-step sampling run, ending in 0 (n, like
  `schedule_from`'s start sigma, as ragdp.sampling.resolve checked it: in `max_steps`);
- `denoiser(net, cond)`: the network wrapped into D(x, sigma) -> x0 in VE coordinates
  (x = x0 + sigma * eps);
- `prior(noise, sigma)`: the start sample of a plain run from standard-normal `noise`;
- `loss(net, x0, cond, generator)`: the training objective.

For a VP model sigma = sqrt((1 - abar) / abar) and the VP sample is x / sqrt(1 + sigma^2).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal

import torch

from .solvers import Denoiser

Net = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""(sample (B,T,A), step (B,), cond (B,C)) -> (B,T,A)."""


def squaredcos_cap_v2_betas(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """The cosine schedule of Nichol & Dhariwal (diffusers' squaredcos_cap_v2), in float64."""
    def abar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1 - abar((i + 1) / num_steps) / abar(i / num_steps), max_beta)
             for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float64)


@dataclass(frozen=True)
class VPConfig:
    num_train_steps: int = 100
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = "squaredcos_cap_v2"
    beta_start: float = 1e-4           # linear schedules only
    beta_end: float = 0.02             # linear schedules only
    clip_sample: bool = True           # clip the x0 estimate to [-clip_sample_range, +range]
    timestep_spacing: Literal["trailing", "leading", "linspace"] = "trailing"
    default_sampler: str = "ddpm"
    default_steps: int = 100
    # Options of imported policies (ragdp.convert); at their defaults they are left out of the
    # saved dict, so bundles written before they existed read and fingerprint as before.
    prediction_type: Literal["epsilon", "sample"] = "epsilon"   # what the network predicts
    clip_sample_range: float = 1.0

    def __post_init__(self):
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"unknown prediction_type {self.prediction_type!r} "
                             "(expected 'epsilon' or 'sample')")
        if not self.clip_sample_range > 0:
            raise ValueError(f"clip_sample_range must be positive, got {self.clip_sample_range}")


# VPConfig fields added after bundles were first written: omitted from to_dict at their default.
_VP_OPTIONAL = {"prediction_type": "epsilon", "clip_sample_range": 1.0}


@dataclass(frozen=True)
class VEConfig:
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0
    sigma_data: float = 0.5
    p_mean: float = -1.2               # training sigma ~ lognormal(p_mean, p_std)
    p_std: float = 1.2
    clip_sample: bool = False
    default_sampler: str = "dpmpp"
    default_steps: int = 40
    max_steps: int = 1000


def karras_ramp(n: int, sigma_hi: float, sigma_lo: float, rho: float) -> torch.Tensor:
    """n sigmas from sigma_hi to sigma_lo, evenly spaced in sigma^(1/rho) (Karras et al. 2022),
    then 0, in float64."""
    ramp = torch.linspace(0, 1, n, dtype=torch.float64) if n > 1 else \
        torch.zeros(1, dtype=torch.float64)
    inv_rho = 1.0 / rho
    sig = (sigma_hi**inv_rho + ramp * (sigma_lo**inv_rho - sigma_hi**inv_rho)) ** rho
    return torch.cat([sig, sig.new_zeros(1)])


def partial_ramp(n: int, sigma_hi: float, sigma_lo: float, rho: float) -> torch.Tensor:
    """An n-step run that starts part-way down the noise range (SDEdit): n + 1 Karras sigmas
    from `sigma_hi` to `sigma_lo` whose last is replaced by 0, so that every step moves (a
    plain n-step ramp would spend its last evaluation at sigma_lo, where the sample no longer
    changes): n = 1 is sigma_hi -> 0, n = 2 goes through the ramp's midpoint."""
    ramp = karras_ramp(n + 1, sigma_hi, sigma_lo, rho)[:-2]
    ramp[0] = sigma_hi                  # exactly the start, not its round trip through rho
    return torch.cat([ramp, torch.zeros(1, dtype=torch.float64)])


def _per_row(v: torch.Tensor, batch: int) -> torch.Tensor:
    """A scalar or per-row step input as the network's (B,) vector."""
    v = v.reshape(-1)
    return v.expand(batch) if v.numel() == 1 else v


def _clip(x0: torch.Tensor, enabled: bool, limit: float = 1.0) -> torch.Tensor:
    return x0.clamp(-limit, limit) if enabled else x0


class VPNoiseModel:
    """DDPM: discrete timesteps t = 0..T-1, the network predicts the added noise (epsilon) or,
    with prediction_type "sample", the clean sample x0 itself."""

    kind = "vp"

    def __init__(self, cfg: VPConfig = VPConfig()):
        self.cfg = cfg
        T = cfg.num_train_steps
        if cfg.beta_schedule == "squaredcos_cap_v2":
            betas = squaredcos_cap_v2_betas(T)
        elif cfg.beta_schedule == "linear":
            betas = torch.linspace(cfg.beta_start, cfg.beta_end, T, dtype=torch.float64)
        elif cfg.beta_schedule == "scaled_linear":
            betas = torch.linspace(cfg.beta_start**0.5, cfg.beta_end**0.5, T,
                                   dtype=torch.float64) ** 2
        else:
            raise ValueError(f"unknown beta schedule {cfg.beta_schedule!r}")
        self.betas = betas
        self.alphas_cumprod = torch.cumprod(1 - betas, dim=0)
        # sigma of every training timestep, increasing with t
        self.train_sigmas = ((1 - self.alphas_cumprod) / self.alphas_cumprod).sqrt()
        self._log_sigmas = self.train_sigmas.log()

    # -- schedule ---------------------------------------------------------------------------
    @property
    def max_steps(self) -> int:
        return self.cfg.num_train_steps

    @property
    def sigma_max(self) -> float:
        return float(self.train_sigmas[-1])

    @property
    def sigma_min(self) -> float:
        return float(self.train_sigmas[0])

    PARTIAL_RHO = 7.0
    """The Karras spacing of partial runs (ragdp-sde / ragdp-warm) on a DDPM model, as
    k-diffusion and diffusers (use_karras_sigmas) space the sigmas of discrete models."""

    def schedule_from(self, n: int, sigma_hi: float) -> torch.Tensor:
        """An n-step run from `sigma_hi`, inside the trained range [sigma(t=0), sigma(t=T-1)],
        on a Karras ramp down to sigma(t=0) whose last point is 0 (`partial_ramp`). The
        network sees the fractional timesteps of these sigmas (`sigma_to_t`, exact on the
        trained grid), as k-diffusion evaluates a discrete epsilon model between its steps."""
        return partial_ramp(n, sigma_hi, self.sigma_min, self.PARTIAL_RHO)

    def timesteps(self, n: int) -> torch.Tensor:
        """The n decreasing timesteps of an n-step run (diffusers' spacing conventions)."""
        T = self.cfg.num_train_steps
        spacing = self.cfg.timestep_spacing
        if spacing == "trailing":
            ts = torch.round(torch.arange(T, 0, -T / n, dtype=torch.float64)) - 1
        elif spacing == "leading":
            ts = (torch.arange(n, dtype=torch.float64) * (T // n)).round().flip(0)
        elif spacing == "linspace":
            ts = torch.linspace(0, T - 1, n, dtype=torch.float64).round().flip(0)
        else:
            raise ValueError(f"unknown timestep spacing {spacing!r}")
        return ts.long()

    def schedule(self, n: int) -> torch.Tensor:
        sig = self.train_sigmas[self.timesteps(n)]
        return torch.cat([sig, sig.new_zeros(1)])

    def sigma_to_t(self, sigma: torch.Tensor) -> torch.Tensor:
        """Fractional timestep for sigma by interpolation in log sigma (exact on the grid)."""
        log_sigma = sigma.double().log().reshape(-1)
        idx = torch.searchsorted(self._log_sigmas, log_sigma).clamp(1, len(self._log_sigmas) - 1)
        lo, hi = self._log_sigmas[idx - 1], self._log_sigmas[idx]
        w = ((log_sigma - lo) / (hi - lo)).clamp(0, 1)
        return (idx - 1 + w).reshape(sigma.shape)

    # -- sampling ---------------------------------------------------------------------------
    def prior(self, noise: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """DDPM starts from N(0, I) in VP coordinates: x = noise * sqrt(1 + sigma^2)."""
        return noise * torch.sqrt(1 + sigma**2).to(noise.dtype)

    def denoiser(self, net: Net, cond: torch.Tensor) -> Denoiser:
        clip, limit = self.cfg.clip_sample, self.cfg.clip_sample_range
        predicts_sample = self.cfg.prediction_type == "sample"

        def denoise(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
            if sigma.numel() == 1:      # sampling: one sigma for the batch, inputs cached
                t, sigma, scale = self._step_inputs(float(sigma), x.dtype, x.device)
                t = t.expand(x.shape[0])
            else:                       # per-row sigmas (distillation)
                t = self.sigma_to_t(sigma).to(x.dtype).reshape(-1)
                sigma = sigma.to(x.dtype)
                scale = torch.sqrt(1 + sigma**2)
            out = net(x / scale, t, cond)
            return _clip(out if predicts_sample else x - sigma * out, clip, limit)

        return denoise

    @functools.lru_cache(maxsize=4096)  # noqa: B019 - one model per policy, few sigmas
    def _step_inputs(self, sigma: float, dtype: torch.dtype, device: torch.device
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What one sigma's evaluation needs, computed once per (sigma, dtype, device) and
        exactly as before: the fractional timestep, sigma and sqrt(1 + sigma^2) in `dtype`."""
        s64 = torch.tensor(sigma, dtype=torch.float64)
        t = self.sigma_to_t(s64).to(dtype).to(device)
        s = s64.to(dtype).to(device)
        return t, s, torch.sqrt(1 + s**2)

    # -- training ---------------------------------------------------------------------------
    def loss(self, net: Net, x0: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        B = x0.shape[0]
        t = torch.randint(0, self.cfg.num_train_steps, (B,), generator=generator,
                          device=generator.device if generator is not None else "cpu")
        t = t.to(x0.device)
        eps = torch.randn(x0.shape, generator=generator, device=t.device,
                          dtype=x0.dtype).to(x0.device)
        abar = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype).view(B, *([1] * (x0.ndim - 1)))
        xt = abar.sqrt() * x0 + (1 - abar).sqrt() * eps
        target = x0 if self.cfg.prediction_type == "sample" else eps
        return torch.mean((net(xt, t.to(x0.dtype), cond) - target) ** 2)

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self.cfg).items()
             if not (k in _VP_OPTIONAL and v == _VP_OPTIONAL[k])}
        return {"kind": self.kind, **d}


class VENoiseModel:
    """EDM (Karras et al. 2022): continuous sigma, preconditioned sample prediction."""

    kind = "ve"

    def __init__(self, cfg: VEConfig = VEConfig()):
        self.cfg = cfg

    @property
    def max_steps(self) -> int:
        return self.cfg.max_steps

    @property
    def sigma_max(self) -> float:
        return self.cfg.sigma_max

    def schedule(self, n: int) -> torch.Tensor:
        """Karras sigmas: n values from sigma_max to sigma_min (rho spacing), then 0."""
        return self._karras(n)

    @property
    def sigma_min(self) -> float:
        return self.cfg.sigma_min

    def _karras(self, n: int, sigma_hi: float | None = None) -> torch.Tensor:
        c = self.cfg
        return karras_ramp(n, c.sigma_max if sigma_hi is None else sigma_hi, c.sigma_min, c.rho)

    def schedule_from(self, n: int, sigma_hi: float) -> torch.Tensor:
        """An n-step run from `sigma_hi` down (SDEdit on a VE model, `partial_ramp`)."""
        return partial_ramp(n, sigma_hi, self.cfg.sigma_min, self.cfg.rho)

    def preconditioning(self, sigma: torch.Tensor) -> tuple[torch.Tensor, ...]:
        sd = self.cfg.sigma_data
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = sigma * sd / torch.sqrt(sigma**2 + sd**2)
        c_in = 1 / torch.sqrt(sigma**2 + sd**2)
        c_noise = torch.log(sigma) / 4
        return c_skip, c_out, c_in, c_noise

    def prior(self, noise: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return noise * sigma.to(noise.dtype)

    def _denoise(self, net: Net, x: torch.Tensor, sigma: torch.Tensor, cond: torch.Tensor,
                 target: torch.Tensor | None = None) -> torch.Tensor:
        """sigma broadcastable to x (per-row sigmas in training, a scalar when sampling);
        `target`, likewise, is the extra step input of a CTM student's network."""
        c_skip, c_out, c_in, c_noise = self.preconditioning(sigma)
        extra = () if target is None else (_per_row(target, x.shape[0]),)
        return c_skip * x + c_out * net(c_in * x, _per_row(c_noise, x.shape[0]), cond, *extra)

    def denoiser(self, net: Net, cond: torch.Tensor) -> Denoiser:
        clip = self.cfg.clip_sample

        def denoise(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
            if sigma.numel() != 1:      # per-row sigmas (distillation)
                return _clip(self._denoise(net, x, sigma.to(x.dtype), cond), clip)
            c_skip, c_out, c_in, c_noise = self._scalings(float(sigma), x.dtype, x.device)
            out = net(c_in * x, c_noise.expand(x.shape[0]), cond)
            return _clip(c_skip * x + c_out * out, clip)

        return denoise

    @functools.lru_cache(maxsize=4096)  # noqa: B019 - one model per policy, few sigmas
    def _scalings(self, sigma: float, dtype: torch.dtype, device: torch.device
                  ) -> tuple[torch.Tensor, ...]:
        """The preconditioning of one sampling sigma in `dtype`, computed once, exactly as
        `_denoise` computes it per call."""
        s = torch.tensor(sigma, dtype=torch.float64).to(dtype).to(device)
        return self.preconditioning(s)

    def loss(self, net: Net, x0: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        B = x0.shape[0]
        gdev = generator.device if generator is not None else "cpu"
        n = torch.randn((B,), generator=generator, device=gdev, dtype=x0.dtype).to(x0.device)
        sigma = torch.exp(self.cfg.p_mean + self.cfg.p_std * n).view(B, *([1] * (x0.ndim - 1)))
        eps = torch.randn(x0.shape, generator=generator, device=gdev, dtype=x0.dtype).to(x0.device)
        denoised = self._denoise(net, x0 + sigma * eps, sigma, cond)
        sd = self.cfg.sigma_data
        weight = (sigma**2 + sd**2) / (sigma * sd) ** 2
        return torch.mean(weight * (denoised - x0) ** 2)

    def to_dict(self) -> dict:
        return {"kind": self.kind, **asdict(self.cfg)}


@dataclass(frozen=True)
class CTMConfig(VEConfig):
    default_sampler: str = "ctm"
    default_steps: int = 2
    max_steps: int = 40


class CTMJumper:
    """A CTM student wrapped once: `jump(x, t, s)` = G(x_t, t, s), the estimate of the
    probability-flow ODE's solution at sigma s from x at sigma t; calling it as a denoiser
    D(x, sigma) is the jump to 0."""

    def __init__(self, model: CTMNoiseModel, net: Net, cond: torch.Tensor):
        self.model, self.net, self.cond = model, net, cond

    def jump(self, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return self.model.jump(self.net, x, t, s, self.cond)

    def __call__(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return self.jump(x, sigma, torch.zeros_like(sigma))


class CTMNoiseModel(VENoiseModel):
    """A consistency-trajectory student (Kim et al. 2024; Consistency Policy) of an EDM
    teacher: G(x_t, t, s) = (s/t) x_t + (1 - s/t) g(x_t, t, s), where g is the EDM-
    preconditioned network that also sees the target sigma s. The distillation objective lives
    in ragdp/distill.py (it needs the teacher); `loss` here is the denoising term alone."""

    kind = "ctm"

    def __init__(self, cfg: CTMConfig = CTMConfig()):
        super().__init__(cfg)

    def schedule(self, n: int) -> torch.Tensor:
        """n jumps: n + 1 Karras sigmas from sigma_max to sigma_min whose last is replaced by
        0, so that every jump moves (n = 1 is sigma_max -> 0, n = 2 goes through ~2.5)."""
        return partial_ramp(n, self.cfg.sigma_max, self.cfg.sigma_min, self.cfg.rho)

    def target_input(self, s: torch.Tensor) -> torch.Tensor:
        """The network's input for the target sigma (sigma_min stands in for 0)."""
        return torch.log(s.clamp(min=self.cfg.sigma_min)) / 4

    def g(self, net: Net, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor,
          cond: torch.Tensor) -> torch.Tensor:
        """t, s broadcastable to x (per-row in training, scalars when sampling)."""
        return self._denoise(net, x, t, cond, target=self.target_input(s))

    def jump(self, net: Net, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor,
             cond: torch.Tensor) -> torch.Tensor:
        t, s = t.to(x.dtype), s.to(x.dtype)
        ratio = s / t
        return _clip(ratio * x + (1 - ratio) * self.g(net, x, t, s, cond), self.cfg.clip_sample)

    def denoiser(self, net: Net, cond: torch.Tensor) -> CTMJumper:
        return CTMJumper(self, net, cond)

    def loss(self, net: Net, x0: torch.Tensor, cond: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """EDM's weighted denoising loss on g(x_t, t, t) (CTM's DSM term)."""
        return super().loss(lambda x, step, c: net(x, step, c, step), x0, cond, generator)


NoiseModel = VPNoiseModel | VENoiseModel | CTMNoiseModel
_KINDS = {"vp": (VPNoiseModel, VPConfig), "ve": (VENoiseModel, VEConfig),
          "ctm": (CTMNoiseModel, CTMConfig)}


def noise_model_from_dict(d: dict) -> NoiseModel:
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in _KINDS:
        raise ValueError(f"unknown noise model kind {kind!r} (expected one of {sorted(_KINDS)})")
    model_cls, cfg_cls = _KINDS[kind]
    return model_cls(cfg_cls(**d))
