"""OpenVINO (CPU) over the exported FiLM-split trunk, one static-shape model per batch bucket.

Static shapes let OpenVINO fuse the element-wise work (GroupNorm, Mish, FiLM) into its
convolutions' neighbours, which a dynamic batch axis does not: a batch is padded up to its
bucket (rows are independent, so padding never changes a real row) and batches above the
largest bucket run in chunks. The precision is always set explicitly: without the hint,
CPUs with AMX / AVX-512 bf16 would run bf16 and drift from eager by ~1e-2.

Precisions: `f32` (the default); `bf16` (opt-in: the inference precision hint, so weights and
arithmetic are bf16 where the CPU has bf16 instructions, AVX512_BF16 or AMX; elsewhere OpenVINO
runs f32); `int8` (opt-in: int8 weights, f32 activations, on the trunk's matmul form:
ragdp/runtime/compress.py).

Two forms of the graph, two engines: `openvino` compiles the network's convolutions (the
`matmul` form for int8), `openvino_matmul` the matmul form (ragdp/runtime/matmul.py) in every
precision, where OpenVINO runs FullyConnected kernels over pre-packed weight matrices instead of
convolutions. Which is faster depends on the network and the batch: on LeRobot's default-size
U-Net (512/1024/2048) the matrix products take about half the convolutions' time at batch 4
and 16 and at most as long at batch 1 (bench.runtime_large, docs/core.md), on the small
presets the convolutions hold their own; `auto` builds both and picks per batch bucket.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import torch

from ..unet import ConditionalUnet1D
from .base import (
    DEFAULT_BUCKETS,
    BackendError,
    BackendUnavailable,
    check_precision,
    chunks_in_buckets,
    require_cpu,
)
from .eager import FilmBackend
from .export import INPUTS, trunk_onnx


class _Bucket:
    """One compiled model and its infer request, with inputs written in place."""

    def __init__(self, compiled, rows: int):
        self.rows = rows
        self.request = compiled.create_infer_request()
        self.sample = self.request.get_input_tensor(0).data
        self.films = self.request.get_input_tensor(1).data
        self.sample[...] = 0
        self.films[...] = 0

    def run(self, sample: np.ndarray, films: np.ndarray) -> np.ndarray:
        n = len(sample)
        self.sample[:n] = sample
        self.films[:n] = films
        self.request.infer()
        return self.request.get_output_tensor(0).data[:n].copy()


class OpenVINOBackend(FilmBackend):
    kind = "openvino"
    form: str | None = None                 # the graph compiled; None: conv (matmul for int8)

    def __init__(self, net: ConditionalUnet1D, horizon: int, cache_dir: str | Path | None = None,
                 fingerprint: str | None = None, precision: str = "f32",
                 threads: int | None = None, buckets: tuple[int, ...] = DEFAULT_BUCKETS):
        try:
            import openvino as ov
        except ImportError as e:
            raise BackendUnavailable(f"openvino is not installed ({e}); "
                                     "pip install 'ragdp[fast]'") from None
        require_cpu(net, self.kind)
        super().__init__(net)
        self.precision = check_precision(precision, ("f32", "bf16", "int8"), self.kind)
        self.horizon, self.buckets = horizon, tuple(sorted(set(buckets)))
        self.form = self.form or ("matmul" if self.precision == "int8" else "conv")
        self.file = trunk_onnx(net, self.split, horizon, cache_dir, fingerprint, form=self.form)
        self.version = ov.__version__
        self.config = {"INFERENCE_NUM_THREADS": threads or torch.get_num_threads(),
                       "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                       "INFERENCE_PRECISION_HINT": "bf16" if self.precision == "bf16"
                       else "f32"}
        core = ov.Core()
        try:
            # one model read, cloned per bucket: the clones share its constants, so each extra
            # bucket costs its compiled kernels, not another copy of the weights (measured:
            # 100 MiB instead of 159 MiB for buckets 1, 4, 16 of the cpu preset)
            self._model = core.read_model(str(self.file.path))
            if self.precision == "int8":
                from .compress import ov_int8
                if not ov_int8(self._model):
                    raise BackendError("no matrix product to compress in the export")
            self._buckets = {b: _Bucket(self._compile(core, b), b) for b in self.buckets}
            self._model = None                  # (the compiled models keep what they need)
        except Exception as e:  # noqa: BLE001 - any compile failure means: not this backend
            raise BackendError(f"openvino could not compile the exported network: "
                               f"{str(e).strip().splitlines()[-1] if str(e) else e!r}") from None
        self._lock = threading.Lock()

    def keep_buckets(self, buckets: tuple[int, ...]) -> None:
        """Drop the compiled models of the other buckets (each holds its own copy of the
        weights in OpenVINO's layout: ~0.9 GiB apiece for LeRobot's default-size U-Net), once
        `auto` has given those batch sizes to another engine."""
        keep = tuple(sorted(b for b in set(buckets) if b in self._buckets))
        if keep and keep != self.buckets:
            with self._lock:
                self._buckets = {b: self._buckets[b] for b in keep}
                self.buckets = keep

    def _compile(self, core, rows: int):
        model = self._model.clone()
        model.reshape({INPUTS[0]: [rows, self.horizon, self.net.cfg.input_dim],
                       INPUTS[1]: [rows, self.split.dim]})
        try:
            return core.compile_model(model, "CPU", self.config)
        except RuntimeError as e:
            if "snippets" not in str(e).lower() and "jitter" not in str(e):
                raise
            # some OpenVINO releases fail to tokenise a fused subgraph: compile without that pass
            return core.compile_model(model, "CPU", {**self.config, "SNIPPETS_MODE": "DISABLE"})

    def run(self, sample, films):
        B = sample.shape[0]
        if sample.shape[1] != self.horizon:
            return self.trunk(sample, films)
        x = sample.numpy()
        f = films.expand(B, -1).numpy()
        with self._lock:
            outs = [self._buckets[b].run(x[i:i + n], f[i:i + n])
                    for i, n, b in chunks_in_buckets(B, self.buckets)]
        return torch.from_numpy(outs[0] if len(outs) == 1 else np.concatenate(outs))

    def describe(self) -> dict:
        return {**super().describe(), "openvino": self.version, "onnx": str(self.file.path),
                "from_cache": self.file.cached, "buckets": list(self.buckets), "form": self.form}


class OpenVINOMatMulBackend(OpenVINOBackend):
    """OpenVINO on the trunk's matmul form in every precision (f32 included): FullyConnected
    kernels over pre-packed weight matrices instead of convolutions."""

    kind = "openvino_matmul"
    form = "matmul"
