"""The FiLM split: the observation's share of the conditioning, computed once per call.

Every FiLM residual block of ConditionalUnet1D computes film = Linear(Mish(cat(emb, cond))).
Mish is elementwise, so this is W_e Mish(emb) + W_c Mish(cond) + b with W = [W_e | W_c]:

- the condition's share W_c Mish(cond) + b of all blocks is one matrix product per call
  (`FilmSplit.cond_film`), not one per block per network evaluation;
- the step's share W_e Mish(emb(step)) of all blocks is one matrix product per distinct step
  value (`FilmSplit.step_film`), kept in a small cache keyed by the step value: a sampling plan
  runs the same steps on every call, so in steady state the step MLP does not run at all;
- the rest of the network (`Trunk`: the convolutions, taking the summed FiLM terms of all blocks
  as one (B, F) input) is what the engines export and run per evaluation.

The weights are read once when the split is built: rebuild it after changing the network.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from ..unet import ConditionalUnet1D

CACHE_BYTES = 16 * 2**20  # the step-term cache's budget


class FilmSplit:
    """The stacked FiLM weights of a ConditionalUnet1D, split into the step and condition
    shares. `films = cond_film(cond) + step_film(step)` is (B, F) with F = the summed widths of
    all blocks' FiLM terms, in `net.film_blocks()` order (`widths`)."""

    def __init__(self, net: ConditionalUnet1D):
        self.net = net
        blocks = net.film_blocks()
        e = net.cfg.step_embed_dim
        with torch.no_grad():
            weights = [b.film[1].weight.detach() for b in blocks]
            self.w_step = torch.cat([w[:, :e] for w in weights]).contiguous()
            self.w_cond = torch.cat([w[:, e:] for w in weights]).contiguous()
            self.bias = torch.cat([b.film[1].bias.detach() for b in blocks]).contiguous()
        self.widths = [w.shape[0] for w in weights]
        self.dim = sum(self.widths)
        self._cache: OrderedDict[tuple[float, ...], torch.Tensor] = OrderedDict()
        self._cache_size = max(64, CACHE_BYTES // (4 * self.dim))
        self._lock = threading.Lock()

    def cond_film(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, cond_dim) -> (B, F): the condition's share of every block's FiLM term (+ bias)."""
        return F.linear(F.mish(cond), self.w_cond.to(cond.dtype), self.bias.to(cond.dtype))

    def _step_film(self, step: torch.Tensor, target: torch.Tensor | None) -> torch.Tensor:
        net = self.net
        emb = net.step_encoder(step)
        if net.target_encoder is not None:
            if target is None:
                raise ValueError("this network needs a target step (it is a CTM student)")
            emb = emb + net.target_encoder(target)
        elif target is not None:
            raise ValueError("this network takes no target step")
        return F.linear(F.mish(emb), self.w_step.to(emb.dtype))

    def step_film(self, step: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
        """The step's share: (F,) when every row has the same step (and target) input -- a
        scalar or an expanded vector, as the noise models pass it -- else (B, F)."""
        uniform = _uniform(step) and (target is None or _uniform(target))
        if not uniform:
            batch = max(step.numel(), target.numel() if target is not None else 1)
            return self._step_film(_rows(step, batch),
                                   None if target is None else _rows(target, batch))
        key = (float(step.reshape(-1)[0]),) + \
            (() if target is None else (float(target.reshape(-1)[0]),))
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        one = step.reshape(-1)[:1].float()
        tgt = None if target is None else target.reshape(-1)[:1].float()
        with torch.inference_mode():
            value = self._step_film(one, tgt)[0].clone()
        with self._lock:
            self._cache[key] = value
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return value

    def films(self, step: torch.Tensor, cond: torch.Tensor,
              target: torch.Tensor | None = None) -> torch.Tensor:
        """The (B, F) FiLM terms of one evaluation, from scratch (tests and export examples)."""
        return self.cond_film(cond) + self.step_film(step, target)


def _uniform(v: torch.Tensor) -> bool:
    """A scalar, one element, or an expanded (stride-0) vector: one value for every row."""
    return v.numel() == 1 or (v.ndim == 1 and v.stride(0) == 0)


def _rows(v: torch.Tensor, batch: int) -> torch.Tensor:
    v = v.reshape(-1)
    return v.expand(batch) if v.numel() == 1 else v


class Trunk(nn.Module):
    """The network from the summed FiLM terms: (sample (B, T, A), films (B, F)) -> (B, T, A).
    This is the graph the engines export; it holds the network's own modules (no copies)."""

    def __init__(self, net: ConditionalUnet1D, widths: list[int]):
        super().__init__()
        self.net = net
        bounds, start = [], 0
        for w in widths:
            bounds.append((start, start + w))
            start += w
        self.bounds = bounds

    def forward(self, sample: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        return self.net.forward_with_film(sample, [films[:, a:b] for a, b in self.bounds])
