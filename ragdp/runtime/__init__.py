"""Denoiser backends: one ConditionalUnet1D forward on eager torch, torch over the FiLM split,
torch.compile, ONNX Runtime or OpenVINO, behind one interface (ragdp/runtime/base.py).

    backend = make_backend(net, "auto", horizon=16, cache_dir=..., fingerprint=...)
    ctx = backend.prepare(cond)                  # once per call
    out = backend.forward(sample, step, ctx)     # per network evaluation
    net_like = backend.bind(cond)                # or: a net(sample, step, cond) callable
"""

from .base import (
    DEFAULT_BUCKETS,
    PRECISIONS,
    Backend,
    BackendError,
    BackendUnavailable,
    BoundNet,
    Context,
)
from .factory import AUTO_CANDIDATES, KINDS, check_against_eager, make_backend

__all__ = ["AUTO_CANDIDATES", "DEFAULT_BUCKETS", "KINDS", "PRECISIONS", "Backend",
           "BackendError", "BackendUnavailable", "BoundNet", "Context", "check_against_eager",
           "make_backend"]
