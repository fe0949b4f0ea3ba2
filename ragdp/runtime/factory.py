"""make_backend: a backend by name, checked against eager, with the eager fallback."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from ..unet import ConditionalUnet1D
from .base import DEFAULT_BUCKETS, Backend, BackendError, BackendUnavailable
from .eager import EagerBackend, TorchFilmBackend

log = logging.getLogger("ragdp.runtime")

KINDS = ("auto", "eager", "torch", "compile", "onnxruntime", "openvino", "openvino_matmul",
         "cudagraph")
AUTO_CANDIDATES = ("openvino", "openvino_matmul", "onnxruntime", "torch", "eager")
CUDA_CANDIDATES = ("cudagraph", "torch", "eager")     # auto's, for a network on a GPU
# the largest |backend - eager| accepted by the build-time check, relative to max(1, |eager|)
CHECK_TOLERANCE = {"f32": 1e-4, "bf16": 0.25, "int8": 0.25, "f16": 0.05}


def _build(kind: str, net: ConditionalUnet1D, horizon: int, cache_dir, fingerprint, precision,
           threads, buckets) -> Backend:
    if kind == "eager":
        return EagerBackend(net, precision)
    if kind == "torch":
        return TorchFilmBackend(net, precision)
    if kind == "compile":
        from .compiled import CompiledBackend
        return CompiledBackend(net, horizon, precision)
    if kind == "onnxruntime":
        from .ort import OnnxRuntimeBackend
        return OnnxRuntimeBackend(net, horizon, cache_dir, fingerprint, precision, threads)
    if kind == "cudagraph":
        from .cudagraph import CudaGraphBackend
        return CudaGraphBackend(net, horizon, precision, buckets)
    if kind in ("openvino", "openvino_matmul"):
        from .ov import OpenVINOBackend, OpenVINOMatMulBackend
        cls = OpenVINOBackend if kind == "openvino" else OpenVINOMatMulBackend
        return cls(net, horizon, cache_dir, fingerprint, precision, threads, buckets)
    raise BackendError(f"unknown backend {kind!r}; choose one of {', '.join(KINDS)}")


def check_against_eager(backend: Backend, horizon: int, rows: tuple[int, ...] = (1, 3),
                        seed: int = 0) -> float:
    """The largest |backend - eager| on random inputs (relative to max(1, |eager|)); raises
    BackendError above the precision's tolerance. Catches an export that lost something."""
    net = backend.net
    device = next(net.parameters()).device
    g = torch.Generator().manual_seed(seed)
    worst = 0.0
    eager = EagerBackend(net)
    for b in rows:
        sample = torch.randn(b, horizon, net.cfg.input_dim, generator=g).to(device)
        cond = torch.randn(b, net.cfg.cond_dim, generator=g).to(device)
        step = (torch.rand(b, generator=g) * 4 - 2).to(device)
        target = (torch.rand(b, generator=g) - 2).to(device) \
            if net.target_encoder is not None else None
        ref = eager(sample, step, cond, target)
        out = backend(sample, step, cond, target)
        if out.shape != ref.shape:
            raise BackendError(f"backend {backend.kind!r} returned {tuple(out.shape)}, "
                               f"eager {tuple(ref.shape)}")
        diff = float((out - ref).abs().max() / max(1.0, float(ref.abs().max())))
        if not diff <= CHECK_TOLERANCE[backend.precision]:   # also catches NaN
            raise BackendError(f"backend {backend.kind!r} differs from eager by {diff:.2e} "
                               f"(tolerance {CHECK_TOLERANCE[backend.precision]:.0e})")
        worst = max(worst, diff)
    return worst


def make_backend(net: ConditionalUnet1D, kind: str = "auto", *, horizon: int = 16,
                 cache_dir: str | Path | None = None, fingerprint: str | None = None,
                 precision: str = "f32", threads: int | None = None,
                 buckets: tuple[int, ...] = DEFAULT_BUCKETS, strict: bool = False,
                 candidates: tuple[str, ...] = AUTO_CANDIDATES, remeasure: bool = False,
                 check: bool = True) -> Backend:
    """The backend `kind` for `net` (in eval mode, weights frozen from here on), for chunks
    of `horizon` steps. Exports go to `cache_dir` (keyed by `fingerprint`, else a hash of the
    weights) and are reused from there. `threads`: intra-op threads of ORT / OpenVINO (default
    torch.get_num_threads()). A backend that is not installed, fails to build or fails the
    check against eager is replaced by eager with one log line, or raises with `strict`.
    `auto` builds `candidates` and picks the fastest per bucket of `buckets`."""
    net = net.eval()
    if kind not in KINDS:
        raise BackendError(f"unknown backend {kind!r}; choose one of {', '.join(KINDS)}")
    args = (net, horizon, cache_dir, fingerprint, precision, threads, tuple(buckets))
    if kind == "auto":
        if next(net.parameters()).device.type == "cuda" and candidates == AUTO_CANDIDATES:
            candidates = CUDA_CANDIDATES          # the CPU engines cannot run it
        return _make_auto(args, candidates, strict, remeasure, check)
    try:
        backend = _build(kind, *args)
        if check and kind != "eager":
            check_against_eager(backend, horizon)
        return backend
    except BackendError as e:
        if strict:
            raise
        reason = str(e)
    except Exception as e:  # a library failing in its own way: fall back
        if strict:
            raise BackendError(f"backend {kind!r} failed to build: {type(e).__name__}: {e}") from e
        reason = f"{type(e).__name__}: {e}"
    log.warning("ragdp.runtime: backend %r unavailable, using eager: %s", kind, reason)
    eager = EagerBackend(net)
    eager.fallback_reason = f"{kind}: {reason}"
    return eager


def _make_auto(args, candidates, strict, remeasure, check) -> Backend:
    from .auto import build_auto
    from .export import weights_digest

    net, horizon, cache_dir, fingerprint, precision, threads, buckets = args
    engines: dict[str, Backend] = {}
    skipped: dict[str, str] = {}
    if precision == "int8":        # OpenVINO's int8 engine runs the matmul form already
        candidates = tuple(k for k in candidates if k != "openvino_matmul") \
            if "openvino" in candidates else candidates
    for kind in candidates:
        try:
            engine = _build(kind, *args)
            if check and kind != "eager":
                check_against_eager(engine, horizon)
            engines[kind] = engine
        except (BackendError, BackendUnavailable) as e:
            skipped[kind] = str(e)
        except Exception as e:  # noqa: BLE001 - a candidate failing in its own way: skipped
            skipped[kind] = f"{type(e).__name__}: {e}"
    if "eager" not in engines and precision == "f32":
        engines["eager"] = EagerBackend(net)
    if strict and skipped:
        raise BackendError("auto: " + "; ".join(f"{k}: {v}" for k, v in skipped.items()))
    if not engines:
        reason = "; ".join(f"{k}: {v}" for k, v in skipped.items())
        log.warning("ragdp.runtime: no auto candidate could be built, using eager: %s", reason)
        eager = EagerBackend(net)
        eager.fallback_reason = f"auto: {reason}"
        return eager
    key = {"fingerprint": fingerprint or weights_digest(net), "precision": precision,
           "threads": threads or torch.get_num_threads()}
    auto = build_auto(engines, buckets, horizon, cache_dir, key, remeasure)
    auto.precision = precision
    auto.skipped = skipped
    log.info("ragdp.runtime: auto picked %s%s",
             ", ".join(f"batch<={b}: {k}" for b, k in auto.table.items()),
             "".join(f"; {k} skipped ({v})" for k, v in skipped.items()))
    return auto
