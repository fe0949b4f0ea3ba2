"""Consistency-trajectory distillation (CTM; Kim et al. 2024, as Consistency Policy does it) of
a student G(x_t, t, s) from an EDM teacher. This is the training RAGDP avoids: the student
needs its own run, on top of the teacher's.

For a batch of clean chunks x0 and per-row sigmas t > u >= s on the teacher's Karras grid
(u one grid step below t, s uniform below it; 0 is the grid's last point):

- the student jumps from x_t = x0 + t z straight to s:       x_s  = G_theta(x_t, t, s);
- the target first follows the teacher's ODE from t to u (one Heun step), then jumps with the
  target network (EMA of the student, no gradient):          x_s' = G_ema(G_heun(x_t, t, u), u, s);
- both are carried to sigma 0 by the target network and compared there (CTM's soft
  consistency matching in data space), so the gradient reaches theta through x_s only;
- plus EDM's weighted denoising loss on g_theta(x, sigma, sigma), CTM's DSM term.

The student starts as the teacher (ragdp/unet.py zero-initialises its target-step input), so
at step 0 G_theta(x, t, s) is one Euler step of the teacher's probability-flow ODE.
"""

from __future__ import annotations

import torch

from .noise import CTMNoiseModel, Net, VENoiseModel


def rows(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return v.to(like.dtype).view(-1, *([1] * (like.ndim - 1)))


def heun_step(denoise, x: torch.Tensor, t: torch.Tensor, u: torch.Tensor,
              sigma_min: float) -> torch.Tensor:
    """One Heun step of dx/dsigma = (x - D(x, sigma)) / sigma from t to u (per-row sigmas);
    rows with u = 0 take the Euler step, as EDM's sampler does."""
    d1 = (x - denoise(x, t)) / t
    x_euler = x + d1 * (u - t)
    u_safe = u.clamp(min=sigma_min)
    d2 = (x_euler - denoise(x_euler, u_safe)) / u_safe
    return torch.where(u > 0, x + (d1 + d2) / 2 * (u - t), x_euler)


class CTMObjective:
    def __init__(self, student: CTMNoiseModel, teacher_model: VENoiseModel, teacher_net: Net,
                 target_net: Net, bins: int = 40, dsm_weight: float = 1.0):
        if bins < 2:
            raise ValueError("the distillation grid needs at least 2 bins")
        self.student, self.teacher_model = student, teacher_model
        self.teacher_net, self.target_net = teacher_net, target_net
        self.grid = teacher_model.schedule(bins)      # bins sigmas, then 0
        self.bins, self.dsm_weight = bins, dsm_weight

    def _jump_or_keep(self, net: Net, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor,
                      cond: torch.Tensor) -> torch.Tensor:
        """G(x, t, s) where s < t, x itself where s = t (then no jump is needed)."""
        t_safe = torch.where(s < t, t, t + 1.0)   # keeps s/t finite on rows that keep x
        return torch.where(s < t, self.student.jump(net, x, t_safe, s, cond), x)

    def __call__(self, net: Net, x0: torch.Tensor, cond: torch.Tensor,
                 generator: torch.Generator | None = None) -> torch.Tensor:
        B, dev = x0.shape[0], x0.device
        gdev = generator.device if generator is not None else "cpu"
        i = torch.randint(0, self.bins, (B,), generator=generator, device=gdev).to(dev)
        span = self.bins - i                                  # choices for s: i+1 .. bins
        j = i + 1 + (torch.rand((B,), generator=generator, device=gdev).to(dev) * span).long() \
            .clamp(max=self.bins - i - 1)
        grid = self.grid.to(dev)
        t, u, s = (rows(grid[k], x0) for k in (i, i + 1, j))
        z = torch.randn(x0.shape, generator=generator, device=gdev, dtype=x0.dtype).to(dev)
        x_t = x0 + t * z

        x_s = self.student.jump(net, x_t, t, s, cond)
        with torch.no_grad():
            teacher = self.teacher_model.denoiser(self.teacher_net, cond)
            x_u = heun_step(teacher, x_t, t, u, self.teacher_model.cfg.sigma_min)
            x_s_target = self._jump_or_keep(self.target_net, x_u, u, s, cond)
            zero = torch.zeros_like(s)
            target0 = self._jump_or_keep(self.target_net, x_s_target, s, zero, cond)
        estimate0 = self._jump_or_keep(self.target_net, x_s, s, torch.zeros_like(s), cond)
        ctm = torch.mean((estimate0 - target0) ** 2)
        dsm = self.student.loss(net, x0, cond, generator)
        return ctm + self.dsm_weight * dsm
