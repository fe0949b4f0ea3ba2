"""int8 weight-only compression of the exported trunk (its `matmul` form), per engine.

- OpenVINO (`ov_int8`): every MatMul whose weights are a 2-D constant gets them as int8 with one
  f32 scale per output column (symmetric, round to nearest): Constant(i8) -> Convert(f32) ->
  Multiply(scale) -> MatMul, the decompression pattern the CPU plugin recognises and keeps
  compressed, decompressing inside its FullyConnected kernels. Built in memory on the model read
  from the f32 file (no NNCF); activations stay f32.
- ONNX Runtime (`ort_int8`): onnxruntime's own MatMulNBitsQuantizer at 8 bits (blocks of
  `ORT_BLOCK` weights along K, symmetric, one f32 scale per block), with accuracy level 4: the
  kernel quantises the activations per block to int8 at run time and multiplies in int8 (the
  only fast MatMulNBits path on a CPU; at level 1, f32 compute, a batch-1 forward of LeRobot's
  default-size U-Net took 1.6 s instead of 52 ms). Written once beside the f32 file.

`weight_bytes` says how many bytes of weights one forward streams in each form: the floor of a
batch-1 forward that is bound by reading them (bench.runtime_large).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

ORT_BLOCK = 32
ORT_ACCURACY_LEVEL = 4


def ov_int8(model) -> int:
    """Compress the 2-D constant weights of every MatMul of an openvino.Model in place; returns
    how many were compressed."""
    import openvino as ov
    import openvino.opset13 as ops

    n = 0
    for op in model.get_ordered_ops():
        if op.get_type_name() != "MatMul":
            continue
        node = op.input(1).get_source_output().get_node()
        if node.get_type_name() != "Constant":
            continue
        w = node.get_data()
        if w.ndim != 2 or w.dtype != np.float32:
            continue
        if op.get_transpose_b():            # (not exported so, but keep the axes right)
            scale = np.abs(w).max(axis=1, keepdims=True) / 127.0
        else:
            scale = np.abs(w).max(axis=0, keepdims=True) / 127.0
        scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
        q = np.clip(np.rint(w / scale), -127, 127).astype(np.int8)
        dq = ops.multiply(ops.convert(ops.constant(q), ov.Type.f32), ops.constant(scale))
        op.input(1).replace_source_output(dq.output(0))
        n += 1
    return n


def ort_int8(src: Path, dst: Path) -> None:
    """Write the MatMulNBits (8-bit) copy of the ONNX file `src` to `dst`."""
    import onnx
    from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

    quiet = logging.getLogger("onnxruntime.quantization.matmul_nbits_quantizer")
    level = quiet.level
    quiet.setLevel(logging.WARNING)      # it logs every node it looks at at INFO
    try:
        q = MatMulNBitsQuantizer(onnx.load(str(src)), bits=8, block_size=ORT_BLOCK,
                                 is_symmetric=True, accuracy_level=ORT_ACCURACY_LEVEL)
        q.process()
        onnx.save_model(q.model.model, str(dst))
    finally:
        quiet.setLevel(level)


def weight_bytes(net, precision: str = "f32", engine: str = "openvino") -> int:
    """Bytes of the trunk's weights (every parameter but the step MLP's and the FiLM layers',
    which run once per distinct step or per call, not per evaluation) in `precision`: f32 4 per
    weight, bf16 2 per convolution weight, int8 1 per weight plus its scales (OpenVINO: one per
    output channel; ONNX Runtime: one per block of ORT_BLOCK)."""
    from torch import nn

    films = {id(p) for b in net.film_blocks() for p in b.film.parameters()}
    steps = {id(p) for m in (net.step_encoder, net.target_encoder) if m is not None
             for p in m.parameters()}
    total = 0
    for mod in net.modules():
        for name, p in mod.named_parameters(recurse=False):
            if id(p) in films or id(p) in steps:
                continue
            n = p.numel()
            conv = isinstance(mod, (nn.Conv1d, nn.ConvTranspose1d)) and name == "weight"
            if precision == "bf16" and conv:
                total += 2 * n
            elif precision == "int8" and conv:
                out = p.shape[1] if isinstance(mod, nn.ConvTranspose1d) else p.shape[0]
                total += n + (4 * n // ORT_BLOCK if engine == "onnxruntime" else 4 * out)
            else:
                total += 4 * n
    return total
