"""Engines for an image policy's camera encoder (ragdp.vision.RgbEncoder).

What an engine runs is the encoder after its resize and centre crop (which stay in torch): the
ResNet-18 trunk, the spatial softmax and the output layer, (N, C, h, w) normalised frames ->
(N, 2K) features. `openvino` (static shapes, one compiled model per bucket of frame counts,
frames padded up to their bucket and chunked above the largest, as the U-Net's OpenVINO backend),
`onnxruntime` (a dynamic frame axis) or `torch` (the module itself, the reference); `auto`
builds those that are installed, checks each against torch (1e-4, relative to max(1, |out|)),
times them per bucket and keeps the fastest (within 10 %, the first in that order). The export
and the table are cached in the runtime's cache directory, keyed by the policy's fingerprint
(which covers the encoder's weights), the camera, the encoder's shape and the versions.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .auto import PREFER_MARGIN, load_table, machine_key, store_table, table_path
from .base import BackendError, BackendUnavailable, bucket_for, chunks_in_buckets
from .export import OPSET, cached_onnx

log = logging.getLogger("ragdp.runtime")

ENCODER_KINDS = ("auto", "openvino", "onnxruntime", "torch")
ENCODER_CANDIDATES = ("openvino", "onnxruntime", "torch")
ENCODER_TOLERANCE = 1e-4
GRAPH_VERSION = 1


class _Head(nn.Module):
    def __init__(self, rgb):
        super().__init__()
        self.rgb = rgb

    def forward(self, x):
        return self.rgb.head(x)


class EncoderEngine:
    """(N, C, h, w) float32 frames, resized and cropped -> (N, 2K) features."""

    kind = ""

    def __init__(self, rgb):
        self.rgb = rgb
        self.shape = (rgb.cfg.image_shape[0], *rgb.cfg.trunk_input)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"kind": self.kind}


class TorchEncoder(EncoderEngine):
    kind = "torch"

    def __call__(self, x):
        with torch.inference_mode():
            return self.rgb.head(x)


def _export(rgb, path: Path) -> None:
    c, h, w = rgb.cfg.image_shape[0], *rgb.cfg.trunk_input
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(_Head(rgb).eval(), (torch.zeros(2, c, h, w),), str(path),
                          input_names=["frames"], output_names=["features"],
                          opset_version=OPSET, dynamo=False,
                          dynamic_axes={"frames": {0: "n"}, "features": {0: "n"}})


def encoder_key(rgb, fingerprint: str | None, camera: int) -> dict:
    from dataclasses import asdict
    if fingerprint is None:
        h = hashlib.sha256()
        for name, t in rgb.state_dict().items():
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
        fingerprint = h.hexdigest()
    key = {"fingerprint": fingerprint, "camera": camera, "encoder": asdict(rgb.cfg),
           "graph_version": GRAPH_VERSION, "opset": OPSET, "torch": torch.__version__}
    return json.loads(json.dumps(key))          # as stored (tuples become lists)


class OpenVINOEncoder(EncoderEngine):
    kind = "openvino"

    def __init__(self, rgb, path: Path, threads: int, buckets: tuple[int, ...]):
        try:
            import openvino as ov
        except ImportError as e:
            raise BackendUnavailable(f"openvino is not installed ({e})") from None
        super().__init__(rgb)
        self.buckets = tuple(sorted(set(buckets)))
        config = {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1,
                  "PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"}
        core = ov.Core()
        model = core.read_model(str(path))
        self._requests = {}
        for b in self.buckets:
            m = model.clone()
            m.reshape({"frames": [b, *self.shape]})
            req = core.compile_model(m, "CPU", config).create_infer_request()
            req.get_input_tensor(0).data[...] = 0
            self._requests[b] = req
        self._lock = threading.Lock()

    def __call__(self, x):
        x = x.detach().float().contiguous().numpy()
        outs = []
        with self._lock:
            for i, n, b in chunks_in_buckets(len(x), self.buckets):
                req = self._requests[b]
                req.get_input_tensor(0).data[:n] = x[i:i + n]
                req.infer()
                outs.append(req.get_output_tensor(0).data[:n].copy())
        return torch.from_numpy(outs[0] if len(outs) == 1 else np.concatenate(outs))

    def describe(self):
        return {"kind": self.kind, "buckets": list(self.buckets)}


class OnnxRuntimeEncoder(EncoderEngine):
    kind = "onnxruntime"

    def __init__(self, rgb, path: Path, threads: int):
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise BackendUnavailable(f"onnxruntime is not installed ({e})") from None
        super().__init__(rgb)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def __call__(self, x):
        out = self.session.run(None, {"frames": x.detach().float().contiguous().numpy()})[0]
        return torch.from_numpy(out)


class AutoEncoder(EncoderEngine):
    kind = "auto"

    def __init__(self, engines: dict[str, EncoderEngine], table: dict[int, str],
                 timings: dict[int, dict[str, float]], from_cache: bool):
        super().__init__(next(iter(engines.values())).rgb)
        self.engines = {k: e for k, e in engines.items() if k in set(table.values())}
        self.table, self.timings, self.from_cache = table, timings, from_cache
        self.buckets = tuple(sorted(table))
        self.skipped: dict[str, str] = {}

    def __call__(self, x):
        return self.engines[self.table[bucket_for(len(x), self.buckets)]](x)

    def describe(self):
        return {"kind": self.kind, "table": {str(b): k for b, k in self.table.items()},
                "best_ms": {str(b): t for b, t in self.timings.items()},
                "from_cache": self.from_cache, "skipped": self.skipped}


def check_encoder(engine: EncoderEngine, seed: int = 0) -> float:
    """The largest |engine - torch| on random frames (relative to max(1, |torch|)); raises
    BackendError above ENCODER_TOLERANCE."""
    g = torch.Generator().manual_seed(seed)
    worst = 0.0
    for n in (1, 3):
        x = torch.randn(n, *engine.shape, generator=g)
        with torch.inference_mode():
            ref = engine.rgb.head(x)
        out = engine(x)
        diff = float((out - ref).abs().max() / max(1.0, float(ref.abs().max())))
        if not diff <= ENCODER_TOLERANCE:
            raise BackendError(f"encoder engine {engine.kind!r} differs from torch by "
                               f"{diff:.2e} (tolerance {ENCODER_TOLERANCE:.0e})")
        worst = max(worst, diff)
    return worst


def _measure(engines: dict[str, EncoderEngine], buckets: tuple[int, ...], rounds: int = 3
             ) -> dict[int, dict[str, float]]:
    g = torch.Generator().manual_seed(1)
    shape = next(iter(engines.values())).shape
    out = {}
    for b in buckets:
        x = torch.randn(b, *shape, generator=g)
        times = {k: [] for k in engines}
        for i in range(rounds + 1):
            for k, e in engines.items():
                t = time.perf_counter()
                e(x)
                if i:
                    times[k].append((time.perf_counter() - t) * 1e3)
        out[b] = {k: min(v) for k, v in times.items()}
    return out


def make_encoder_engine(rgb, kind: str = "auto", *, cache_dir: str | Path | None = None,
                        fingerprint: str | None = None, camera: int = 0,
                        threads: int | None = None, buckets: tuple[int, ...] = (1, 2, 4, 8),
                        strict: bool = False, remeasure: bool = False) -> EncoderEngine:
    """The engine `kind` for one camera encoder; one that cannot be built or fails its check
    falls back to torch with one log line (or raises with `strict`)."""
    if kind not in ENCODER_KINDS:
        raise BackendError(f"unknown encoder engine {kind!r}; choose one of {ENCODER_KINDS}")
    rgb = rgb.eval()
    threads = threads or torch.get_num_threads()
    buckets = tuple(sorted(set(buckets)))
    key = encoder_key(rgb, fingerprint, camera)
    files = {}

    def build(k: str) -> EncoderEngine:
        if k == "torch":
            return TorchEncoder(rgb)
        if "file" not in files:
            files["file"] = cached_onnx(cache_dir, "encoder", key, lambda p: _export(rgb, p))
        path = files["file"].path
        engine = OpenVINOEncoder(rgb, path, threads, buckets) if k == "openvino" \
            else OnnxRuntimeEncoder(rgb, path, threads)
        check_encoder(engine)
        return engine

    if kind != "auto":
        try:
            return build(kind)
        except Exception as e:  # noqa: BLE001 - any failure: the torch reference
            if strict:
                raise BackendError(f"encoder engine {kind!r}: {e}") from e
            log.warning("ragdp.runtime: encoder engine %r unavailable, using torch: %s", kind, e)
            return TorchEncoder(rgb)
    engines, skipped = {}, {}
    for k in ENCODER_CANDIDATES:
        try:
            engines[k] = build(k)
        except Exception as e:  # noqa: BLE001 - a candidate failing in its own way: skipped
            skipped[k] = f"{type(e).__name__}: {e}"
    if strict and skipped:
        raise BackendError("auto encoder: " + "; ".join(f"{k}: {v}" for k, v in skipped.items()))
    table_key = json.loads(json.dumps({
        **key, "machine": machine_key(), "threads": threads, "buckets": list(buckets),
        "engines": sorted(engines), "versions": _versions()}))
    engine = _auto(engines, buckets, cache_dir, table_key, remeasure)
    engine.skipped = skipped
    log.info("ragdp.runtime: encoder (camera %d) auto picked %s%s", camera,
             ", ".join(f"{b} frames: {k}" for b, k in engine.table.items()),
             "".join(f"; {k} skipped ({v})" for k, v in skipped.items()))
    return engine


def _versions() -> dict:
    out = {}
    for pkg in ("openvino", "onnxruntime"):
        try:
            out[pkg] = __import__(pkg).__version__
        except ImportError:
            pass
    return out


def _auto(engines, buckets, cache_dir, key, remeasure) -> AutoEncoder:
    path = table_path(cache_dir, key, prefix="encoder-auto")
    stored = None if remeasure else load_table(path, key, engines)
    if stored is not None:
        return AutoEncoder(engines, *stored, True)
    timings = _measure(engines, buckets)
    order = list(engines)
    table = {b: next(k for k in order if t[k] <= PREFER_MARGIN * min(t.values()))
             for b, t in timings.items()}
    store_table(path, key, table, timings, "encoder")
    return AutoEncoder(engines, table, timings, False)
