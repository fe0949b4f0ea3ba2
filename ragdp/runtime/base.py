"""The denoiser-backend interface the samplers call.

A backend runs one ConditionalUnet1D. Per `Policy.act` call:

    ctx = backend.prepare(cond)                    # once: the observation's FiLM share
    out = backend.forward(sample, step, ctx)       # per network evaluation (NFE)

or, for code that calls a network as net(sample, step, cond[, target]) (ragdp.noise's denoiser
wrappers), `backend.bind(cond)` returns such a callable over one prepared context.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import torch

from ..unet import ConditionalUnet1D

# bf16: OpenVINO on the CPU; int8 (weight-only): OpenVINO and ONNX Runtime on the CPU;
# f16: cudagraph on a GPU. All but f32 are opt-in.
PRECISIONS = ("f32", "bf16", "int8", "f16")
DEFAULT_BUCKETS = (1, 2, 4, 8, 16)


class BackendError(RuntimeError):
    """A backend that cannot be built or run; the message says which and why."""


class BackendUnavailable(BackendError):
    """The backend's package is not installed (or does not work on this machine)."""


@dataclass
class Context:
    """What one call's evaluations share: the condition and, for the FiLM-split backends, its
    share of every block's FiLM term (B, F)."""

    cond: torch.Tensor
    cond_film: torch.Tensor | None = None
    extra: dict = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return self.cond.shape[0]


class Backend(ABC):
    """One engine running one network. Subclasses set `kind` and implement `forward`."""

    kind: str = ""
    precision: str = "f32"

    def __init__(self, net: ConditionalUnet1D):
        self.net = net

    def prepare(self, cond: torch.Tensor) -> Context:
        """Once per call: everything that does not change across its evaluations."""
        return Context(cond)

    @abstractmethod
    def forward(self, sample: torch.Tensor, step: torch.Tensor, ctx: Context,
                target: torch.Tensor | None = None) -> torch.Tensor:
        """One evaluation: sample (B, T, A), step (B,) or a scalar, `target` (CTM students'
        second step input) -> (B, T, A) float32, as net(sample, step, ctx.cond, target)."""

    def bind(self, cond: torch.Tensor) -> BoundNet:
        return BoundNet(self, cond)

    def __call__(self, sample: torch.Tensor, step: torch.Tensor, cond: torch.Tensor,
                 target: torch.Tensor | None = None) -> torch.Tensor:
        return self.forward(sample, step, self.prepare(cond), target)

    def describe(self) -> dict:
        return {"kind": self.kind, "precision": self.precision}


class BoundNet:
    """A backend with one call's context prepared, callable as the network it runs:
    net(sample, step, cond[, target]). `cond` must be the tensor it was bound to (ragdp.noise
    passes it through unchanged); another tensor is prepared afresh."""

    def __init__(self, backend: Backend, cond: torch.Tensor):
        self.backend, self.cond = backend, cond
        self.ctx = backend.prepare(cond)

    def __call__(self, sample: torch.Tensor, step: torch.Tensor,
                 cond: torch.Tensor | None = None,
                 target: torch.Tensor | None = None) -> torch.Tensor:
        ctx = self.ctx if cond is None or cond is self.cond else self.backend.prepare(cond)
        return self.backend.forward(sample, step, ctx, target)


def check_precision(precision: str, supported: tuple[str, ...], kind: str) -> str:
    if precision not in PRECISIONS:
        raise BackendError(f"unknown precision {precision!r}; choose one of {PRECISIONS}")
    if precision not in supported:
        raise BackendError(f"backend {kind!r} runs {'/'.join(supported)} only, not {precision}")
    return precision


def require_cpu(net: ConditionalUnet1D, kind: str) -> None:
    device = next(net.parameters()).device
    if device.type != "cpu":
        raise BackendError(f"backend {kind!r} runs on the CPU; the network is on {device}")


def chunks_in_buckets(batch: int, buckets: tuple[int, ...]):
    """(start, rows, bucket) of each piece of a batch run on static-shape buckets: pieces of at
    most the largest bucket, each in the smallest bucket that holds it."""
    top = buckets[-1]
    for start in range(0, batch, top):
        n = min(top, batch - start)
        yield start, n, bucket_for(n, buckets)


def bucket_for(batch: int, buckets: tuple[int, ...]) -> int:
    """The smallest bucket that holds `batch` rows, else the largest."""
    for b in buckets:
        if batch <= b:
            return b
    return buckets[-1]
