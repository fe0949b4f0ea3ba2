"""torch.compile (inductor) over the FiLM-split trunk.

Compiled at build time for batch 1 and, with a dynamic batch axis, for every larger batch (two
compilations, tens of seconds each on a small CPU; inductor keeps its own on-disk cache, so a
second build in the same environment is faster). Not an `auto` candidate for that reason.
"""

from __future__ import annotations

import warnings

import torch

from ..unet import ConditionalUnet1D
from .base import BackendError, check_precision
from .eager import FilmBackend


class CompiledBackend(FilmBackend):
    kind = "compile"

    def __init__(self, net: ConditionalUnet1D, horizon: int, precision: str = "f32",
                 mode: str | None = None):
        super().__init__(net)
        self.precision = check_precision(precision, ("f32",), self.kind)
        self.horizon = horizon
        try:
            with torch.inference_mode(), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)   # inductor's own imports
                self.compiled = torch.compile(self.trunk, mode=mode)
                for rows in (1, 2):
                    self.compiled(torch.zeros(rows, horizon, net.cfg.input_dim),
                                  torch.zeros(rows, self.split.dim))
        except Exception as e:  # noqa: BLE001 - any compile failure means: not this backend
            raise BackendError(f"torch.compile failed: {type(e).__name__}: "
                               f"{str(e).splitlines()[0] if str(e) else ''}") from None

    def run(self, sample, films):
        if sample.shape[1] != self.horizon:
            return self.trunk(sample, films)
        return self.compiled(sample, films.expand(sample.shape[0], -1))
