"""CUDA graphs over the FiLM-split trunk: one captured graph per batch bucket, replayed per
network evaluation (no Python or kernel-launch cost per layer), in float32 or float16.

Per bucket, static input buffers (sample, FiLM terms) and the output are allocated once and
the trunk is captured after a warm-up on a side stream; a call copies its rows into the
bucket's buffers (padding the rest with zeros: rows are independent, so padding never changes
a real row), replays the graph and copies its rows out. Batches above the largest bucket run
in chunks. The observation's and the step's FiLM shares stay in eager torch (once per call and
once per distinct sigma: ragdp/runtime/film.py).

UNTESTED ON A GPU: no GPU was lent while this was written. On a machine without CUDA the
backend is unavailable and `auto` / `make_backend` fall back as for any other engine
(tests/test_backends.py checks that); the first GPU session should run
`pytest tests/test_backends.py -k cudagraph` (parity at every bucket, f32 and f16) and time it
(bench.runtime measures the CPU engines only).
"""

from __future__ import annotations

import threading

import torch

from ..unet import ConditionalUnet1D
from .base import (
    DEFAULT_BUCKETS,
    BackendError,
    BackendUnavailable,
    check_precision,
    chunks_in_buckets,
)
from .eager import FilmBackend

DTYPES = {"f32": torch.float32, "f16": torch.float16}


class _Graph:
    def __init__(self, trunk: torch.nn.Module, rows: int, horizon: int, input_dim: int,
                 film_dim: int, dtype: torch.dtype, device: torch.device):
        self.rows = rows
        self.sample = torch.zeros(rows, horizon, input_dim, dtype=dtype, device=device)
        self.films = torch.zeros(rows, film_dim, dtype=dtype, device=device)
        stream = torch.cuda.Stream(device)
        stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(stream), torch.inference_mode():
            for _ in range(3):                      # allocations and autotuning, not captured
                trunk(self.sample, self.films)
        torch.cuda.current_stream(device).wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph), torch.inference_mode():
            self.out = trunk(self.sample, self.films)

    def run(self, sample: torch.Tensor, films: torch.Tensor) -> torch.Tensor:
        n = sample.shape[0]
        self.sample[:n].copy_(sample)
        self.films[:n].copy_(films)
        if n < self.rows:
            self.sample[n:].zero_()
            self.films[n:].zero_()
        self.graph.replay()
        return self.out[:n].float().clone()


class CudaGraphBackend(FilmBackend):
    kind = "cudagraph"

    def __init__(self, net: ConditionalUnet1D, horizon: int, precision: str = "f32",
                 buckets: tuple[int, ...] = DEFAULT_BUCKETS):
        device = next(net.parameters()).device
        if not torch.cuda.is_available() or device.type != "cuda":
            raise BackendUnavailable(f"cudagraph needs the network on a CUDA device (it is on "
                                     f"{device}; CUDA available: {torch.cuda.is_available()})")
        super().__init__(net)
        self.precision = check_precision(precision, tuple(DTYPES), self.kind)
        self.dtype = DTYPES[self.precision]
        self.horizon, self.buckets = horizon, tuple(sorted(set(buckets)))
        trunk = self.trunk if self.dtype == torch.float32 else \
            _half_copy(self.trunk)
        try:
            self._graphs = {b: _Graph(trunk, b, horizon, net.cfg.input_dim, self.split.dim,
                                      self.dtype, device) for b in self.buckets}
        except Exception as e:  # noqa: BLE001 - any capture failure means: not this backend
            raise BackendError(f"CUDA graph capture failed: {type(e).__name__}: {e}") from None
        self._lock = threading.Lock()         # the buffers are shared by every caller

    def run(self, sample, films):
        B = sample.shape[0]
        if sample.shape[1] != self.horizon:
            return self.trunk(sample, films)
        films = films.expand(B, -1).to(self.dtype)
        sample = sample.to(self.dtype)
        with self._lock:
            outs = [self._graphs[b].run(sample[i:i + n], films[i:i + n])
                    for i, n, b in chunks_in_buckets(B, self.buckets)]
        return outs[0] if len(outs) == 1 else torch.cat(outs)

    def describe(self) -> dict:
        return {**super().describe(), "buckets": list(self.buckets),
                "device": str(next(self.net.parameters()).device)}


def _half_copy(trunk: torch.nn.Module) -> torch.nn.Module:
    import copy
    return copy.deepcopy(trunk).half().eval()
