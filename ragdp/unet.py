"""The Diffusion Policy CNN backbone: a 1-D temporal U-Net with FiLM conditioning.

The network maps a noisy action chunk (B, T_p, action_dim), a diffusion-step input (B,) and a
global condition (B, cond_dim) -- the flattened, normalised observation window -- to a chunk of
the same shape (an epsilon prediction for VP models, the preconditioned output F for EDM).

The architecture follows Chi et al.'s ConditionalUnet1D: sinusoidal step embedding -> MLP,
concatenated with the observation as the FiLM condition of every residual block; two residual
blocks per level, stride-2 down/up-sampling, two mid blocks.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class UNetConfig:
    """Size of the backbone. `input_dim` is the action dimension, `cond_dim` the flattened
    observation window (obs_dim * T_o)."""

    input_dim: int
    cond_dim: int
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 256
    cond_predict_scale: bool = True
    # A second step input, the jump target s of a consistency-trajectory (CTM) student. Its
    # embedding is added to the step embedding through a zero-initialised last layer, so a
    # student built from a teacher starts as exactly the teacher.
    target_step: bool = False
    # Groups of the final conv block's GroupNorm; None: n_groups. Chi et al.'s and LeRobot's
    # networks build that block with GroupNorm(8) whatever n_groups is (ragdp.convert sets 8).
    # Left out of to_dict while None, so bundles written before it existed read as before.
    final_n_groups: int | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["down_dims"] = list(self.down_dims)
        if d["final_n_groups"] is None:
            del d["final_n_groups"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> UNetConfig:
        d = dict(d)
        d["down_dims"] = tuple(d["down_dims"])
        return cls(**d)


# Named size presets. `paper` is the Diffusion Policy / RAGDP model; `cpu` is the default for
# training and serving on a 2-core machine; `tiny` exists for tests.
PRESETS: dict[str, dict] = {
    "paper": dict(down_dims=(256, 512, 1024), kernel_size=5, n_groups=8, step_embed_dim=256),
    "cpu": dict(down_dims=(64, 128, 256), kernel_size=5, n_groups=8, step_embed_dim=64),
    "tiny": dict(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16),
}


def preset_config(preset: str, input_dim: int, cond_dim: int) -> UNetConfig:
    if preset not in PRESETS:
        raise ValueError(f"unknown network preset {preset!r}; choose one of {sorted(PRESETS)}")
    return UNetConfig(input_dim=input_dim, cond_dim=cond_dim, **PRESETS[preset])


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def _step_mlp(e: int) -> nn.Sequential:
    return nn.Sequential(SinusoidalEmbedding(e), nn.Linear(e, 4 * e), nn.Mish(),
                         nn.Linear(4 * e, e))


class ConvBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks with a FiLM (scale and bias, or bias only) from the condition between."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int,
                 predict_scale: bool):
        super().__init__()
        self.conv1 = ConvBlock(c_in, c_out, kernel_size, n_groups)
        self.conv2 = ConvBlock(c_out, c_out, kernel_size, n_groups)
        self.predict_scale = predict_scale
        self.film = nn.Sequential(nn.Mish(),
                                  nn.Linear(cond_dim, c_out * (2 if predict_scale else 1)))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.forward_film(x, self.film(cond))

    def forward_film(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """The block with its FiLM term `film` = self.film(cond), (B, film width), given."""
        h = self.conv1(x)
        film = film.unsqueeze(-1)
        if self.predict_scale:
            scale, bias = film.chunk(2, dim=1)
            h = scale * h + bias
        else:
            h = h + film
        return self.conv2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, cfg: UNetConfig):
        super().__init__()
        self.cfg = cfg
        k, g, s = cfg.kernel_size, cfg.n_groups, cfg.cond_predict_scale
        e = cfg.step_embed_dim
        self.step_encoder = _step_mlp(e)
        self.target_encoder = None
        if cfg.target_step:
            self.target_encoder = _step_mlp(e)
            nn.init.zeros_(self.target_encoder[-1].weight)
            nn.init.zeros_(self.target_encoder[-1].bias)
        cond_dim = e + cfg.cond_dim

        def block(c_in: int, c_out: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(c_in, c_out, cond_dim, k, g, s)

        dims = (cfg.input_dim, *cfg.down_dims)
        levels = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            self.down.append(nn.ModuleList([
                block(c_in, c_out), block(c_out, c_out),
                nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)]))
        mid = dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):
            # is_last never holds here (one level fewer than `down`), so every up level
            # upsamples, as in the reference implementation.
            self.up.append(nn.ModuleList([
                block(2 * c_out, c_in), block(c_in, c_in),
                nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)]))
        start = cfg.down_dims[0]
        final_g = g if cfg.final_n_groups is None else cfg.final_n_groups
        self.final = nn.Sequential(ConvBlock(start, start, k, final_g),
                                   nn.Conv1d(start, cfg.input_dim, 1))

    def forward(self, sample: torch.Tensor, step: torch.Tensor, cond: torch.Tensor,
                target: torch.Tensor | None = None) -> torch.Tensor:
        """sample (B, T, input_dim), step (B,) float, cond (B, cond_dim) -> (B, T, input_dim).
        `target` (B,) is the jump target's step input, for networks built with target_step."""
        if step.ndim == 0:
            step = step.expand(sample.shape[0])
        emb = self.step_encoder(step)
        if self.target_encoder is not None:
            if target is None:
                raise ValueError("this network needs a target step (it is a CTM student)")
            if target.ndim == 0:
                target = target.expand(sample.shape[0])
            emb = emb + self.target_encoder(target)
        elif target is not None:
            raise ValueError("this network takes no target step")
        c = torch.cat([emb, cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, c), c)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, c)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, c), c))
        return self.final(x).transpose(1, 2)

    def film_blocks(self) -> list[FiLMResidualBlock]:
        """The FiLM residual blocks in the order `forward` evaluates them."""
        blocks = [b for res1, res2, _ in self.down for b in (res1, res2)] + list(self.mid)
        return blocks + [b for res1, res2, _ in self.up for b in (res1, res2)]

    def forward_with_film(self, sample: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        """`forward` with every block's FiLM term given: films[i] = film_blocks()[i].film(c),
        c = cat(step embedding, cond), so the terms can be computed apart (ragdp.runtime
        computes the condition's share once per call). Same operations as `forward`."""
        films = iter(films)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2.forward_film(res1.forward_film(x, next(films)), next(films))
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res.forward_film(x, next(films))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2.forward_film(res1.forward_film(x, next(films)), next(films)))
        return self.final(x).transpose(1, 2)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
