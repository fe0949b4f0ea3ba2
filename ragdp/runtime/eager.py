"""The torch backends: `eager` (the network's own forward, the reference every other backend is
checked against) and `torch` (eager torch over the FiLM split), and the base class of the
engines that run the FiLM-split trunk."""

from __future__ import annotations

from abc import abstractmethod

import torch

from ..unet import ConditionalUnet1D
from .base import Backend, Context, check_precision
from .film import FilmSplit, Trunk


class EagerBackend(Backend):
    """net(sample, step, cond, target) as it is: the reference."""

    kind = "eager"

    def __init__(self, net: ConditionalUnet1D, precision: str = "f32"):
        super().__init__(net)
        self.precision = check_precision(precision, ("f32",), self.kind)
        self.fallback_reason: str | None = None

    def forward(self, sample, step, ctx, target=None):
        with torch.inference_mode():
            extra = () if target is None else (target,)
            return self.net(sample, step, ctx.cond, *extra)

    def describe(self) -> dict:
        d = super().describe()
        if self.fallback_reason:
            d["fallback_reason"] = self.fallback_reason
        return d


class FilmBackend(Backend):
    """A backend over the FiLM split: `prepare` computes the condition's share of the FiLM
    terms once, `forward` adds the (cached) step share and runs the trunk with `run`."""

    def __init__(self, net: ConditionalUnet1D):
        super().__init__(net)
        self.split = FilmSplit(net)
        self.trunk = Trunk(net, self.split.widths).eval()

    def prepare(self, cond: torch.Tensor) -> Context:
        with torch.inference_mode():
            return Context(cond, self.split.cond_film(cond.float()))

    def forward(self, sample, step, ctx, target=None):
        with torch.inference_mode():
            films = ctx.cond_film + self.split.step_film(step, target)
            return self.run(sample.float(), films)

    @abstractmethod
    def run(self, sample: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        """The trunk: (B, T, A), (B, F) -> (B, T, A)."""


class TorchFilmBackend(FilmBackend):
    """Eager torch over the FiLM split (no build step; the fallback-free speed-up)."""

    kind = "torch"

    def __init__(self, net: ConditionalUnet1D, precision: str = "f32"):
        super().__init__(net)
        self.precision = check_precision(precision, ("f32",), self.kind)

    def run(self, sample, films):
        return self.trunk(sample, films)
