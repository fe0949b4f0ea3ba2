"""The network with its convolutions written as matrix products, for weight compression.

OpenVINO's CPU plugin and ONNX Runtime's MatMulNBits keep int8 weights compressed in memory,
and decompress them inside the kernel, only for matrix products (FullyConnected / MatMul), not
for convolutions. A ConditionalUnet1D is convolutions; each is a matrix product over shifted
copies of its input, so `matmul_form(net)` is a twin of the network with every Conv1d
(kernel k, stride s, zero padding p) as

    y = cat_j(pad(x)[:, j : j + s (L_out - 1) + 1 : s]) @ W,    W: (k * C_in, C_out)

and every ConvTranspose1d(kernel 4, stride 2, padding 1), the U-Net's upsampling, as two
matrix products (its even and odd output steps). The twin computes the same function (tested
against eager to float rounding); it shares nothing writable with the original: its weights
are rearranged copies, and the original's modules are left alone (a server keeps serving on
them while an engine is built).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn


class MatMulConv1d(nn.Module):
    """nn.Conv1d (groups 1, dilation 1, zero padding) as one matrix product."""

    def __init__(self, conv: nn.Conv1d):
        super().__init__()
        out_c, in_c, k = conv.weight.shape
        self.k, self.stride, self.pad = k, conv.stride[0], conv.padding[0]
        with torch.no_grad():
            w = conv.weight.detach().permute(2, 1, 0).reshape(k * in_c, out_c)
            self.weight = nn.Parameter(w.contiguous(), requires_grad=False)
            self.bias = None if conv.bias is None else \
                nn.Parameter(conv.bias.detach().clone(), requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:       # (B, C_in, L) -> (B, C_out, L')
        xt = x.transpose(1, 2)
        k, s, p = self.k, self.stride, self.pad
        if k > 1 or s > 1:
            xp = F.pad(xt, (0, 0, p, p)) if p else xt
            lout = (xt.shape[1] + 2 * p - k) // s + 1
            span = s * (lout - 1) + 1
            xt = torch.cat([xp[:, j:j + span:s] for j in range(k)], dim=-1) if k > 1 \
                else xp[:, :span:s]
        y = torch.matmul(xt, self.weight)
        if self.bias is not None:
            y = y + self.bias
        return y.transpose(1, 2)


class MatMulConvTranspose1d(nn.Module):
    """nn.ConvTranspose1d(kernel 4, stride 2, padding 1) as two matrix products: output step
    2m is x[m] W_1 + x[m-1] W_3, step 2m + 1 is x[m] W_2 + x[m+1] W_0."""

    def __init__(self, conv: nn.ConvTranspose1d):
        super().__init__()
        w = conv.weight.detach()                                   # (C_in, C_out, 4)
        with torch.no_grad():
            self.w_even = nn.Parameter(torch.cat([w[:, :, 1], w[:, :, 3]]).contiguous(),
                                       requires_grad=False)
            self.w_odd = nn.Parameter(torch.cat([w[:, :, 2], w[:, :, 0]]).contiguous(),
                                      requires_grad=False)
            self.bias = None if conv.bias is None else \
                nn.Parameter(conv.bias.detach().clone(), requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:       # (B, C_in, L) -> (B, C_out, 2L)
        xt = x.transpose(1, 2)
        n = xt.shape[1]
        xp = F.pad(xt, (0, 0, 1, 1))
        cur, prev, nxt = xp[:, 1:n + 1], xp[:, :n], xp[:, 2:n + 2]
        even = torch.matmul(torch.cat([cur, prev], dim=-1), self.w_even)
        odd = torch.matmul(torch.cat([cur, nxt], dim=-1), self.w_odd)
        y = torch.stack([even, odd], dim=2).reshape(x.shape[0], 2 * n, -1)
        if self.bias is not None:
            y = y + self.bias
        return y.transpose(1, 2)


def _convertible(m: nn.Module) -> bool:
    if isinstance(m, nn.Conv1d):
        return m.groups == 1 and m.dilation[0] == 1 and m.padding_mode == "zeros" \
            and isinstance(m.padding, tuple)
    if isinstance(m, nn.ConvTranspose1d):
        return (m.kernel_size[0], m.stride[0], m.padding[0], m.output_padding[0],
                m.dilation[0], m.groups) == (4, 2, 1, 0, 1, 1)
    return False


def matmul_form(net: nn.Module) -> nn.Module:
    """A twin of `net` (eval mode) whose Conv1d / ConvTranspose1d modules are matrix products;
    every other module and tensor is shared with `net` (read only)."""
    memo = {id(t): t for t in (*net.parameters(), *net.buffers())}
    twin = copy.deepcopy(net, memo)

    def swap(module: nn.Module) -> None:
        for name, child in module.named_children():
            if _convertible(child):
                cls = MatMulConv1d if isinstance(child, nn.Conv1d) else MatMulConvTranspose1d
                setattr(module, name, cls(child))
            else:
                swap(child)

    swap(twin)
    return twin.eval()
