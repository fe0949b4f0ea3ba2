"""ONNX Runtime (CPU) over the exported FiLM-split trunk.

Runs the trunk's matmul form (ragdp/runtime/matmul.py): ONNX Runtime's MatMul kernels beat its
Conv kernels on these shapes (measured on the shipped cpu-preset network: equal at batch 1, half
the time at batch 4 and 16; on LeRobot's default-size U-Net 0.6x the time at batch 1).
Precisions: `f32` (the default) and `int8` (opt-in: MatMulNBits 8-bit weights,
ragdp/runtime/compress.py)."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import torch

from ..unet import ConditionalUnet1D
from .base import BackendError, BackendUnavailable, check_precision, require_cpu
from .eager import FilmBackend
from .export import INPUTS, trunk_onnx


class OnnxRuntimeBackend(FilmBackend):
    kind = "onnxruntime"

    def __init__(self, net: ConditionalUnet1D, horizon: int, cache_dir: str | Path | None = None,
                 fingerprint: str | None = None, precision: str = "f32",
                 threads: int | None = None):
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise BackendUnavailable(f"onnxruntime is not installed ({e}); "
                                     "pip install 'ragdp[fast]'") from None
        require_cpu(net, self.kind)
        super().__init__(net)
        self.precision = check_precision(precision, ("f32", "int8"), self.kind)
        self.horizon = horizon
        self.form = "matmul"
        self.file = trunk_onnx(net, self.split, horizon, cache_dir, fingerprint, form=self.form)
        path = self.file.path
        if self.precision == "int8":
            from .compress import ort_int8
            path = self.file.derived("trunk-int8.onnx", ort_int8)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads or torch.get_num_threads()
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - any session failure means: not this backend
            raise BackendError(f"onnxruntime could not load the exported network: {e}") from None
        self.version = ort.__version__
        self._lock = threading.Lock()

    def run(self, sample, films):
        if sample.shape[1] != self.horizon:
            return self.trunk(sample, films)
        feeds = {INPUTS[0]: np.ascontiguousarray(sample.numpy()),
                 INPUTS[1]: np.ascontiguousarray(films.expand(sample.shape[0], -1).numpy())}
        with self._lock:
            out = self.session.run(None, feeds)[0]
        return torch.from_numpy(out)

    def describe(self) -> dict:
        return {**super().describe(), "onnxruntime": self.version, "onnx": str(self.file.path),
                "from_cache": self.file.cached, "form": self.form}
