"""AMFlow's convolution layer: ``nn.Conv2d`` whose weight gradient on the CPU is nine GEMMs over views.

On one CPU core, oneDNN's weight gradient of a stride-1 3x3 convolution on channels-last input took
about twice its forward pass (PyTorch 2.13; e.g. 8 x 128 x 48 x 80, 128 -> 128 channels: forward 209 ms,
input gradient 190 ms, weight gradient 387 ms), so it was the largest single part of a training step
(BENCHMARKS.md, "One training step"). :class:`Conv2d` computes the same gradient as a sum over the
kernel's taps of ``dY^T X_tap``, each a GEMM over every output pixel, on views of one zero-padded copy of
``X`` (no im2col buffer):

    X  -> Xp [B, H + 2p + 1, W + 2p, Cin]      (X at rows/columns p.., zeros around; one extra row)
    dY -> Gp [B, H + 2p + 1, W + 2p, Cout]     (dY at rows/columns 0.., zeros around)
    flattened to [L, C], tap (ky, kx) is the offset o = ky*d*(W + 2p) + kx*d, and
    dW[:, :, ky, kx] = Gp[q]^T Xp[q + o] summed over q,

since ``Gp`` is zero wherever ``q`` is not an output pixel and, where it is, ``q + o`` stays inside the
same image's padded block. The rows are taken in chunks so that each chunk of ``Gp`` and ``Xp`` is read
from the cache by all nine taps. The forward pass and the input gradient are oneDNN's; the bias gradient
is the sum of ``dY``. Other layers (strided, grouped, not 'same', or on another device) and passes
without gradient are plain ``nn.Conv2d``. The result equals ``nn.Conv2d``'s up to the order of the sums
(tests/flow/test_conv.py).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

#: Rows of the flattened maps per chunk (2048 x 128 channels x 4 bytes = 1 MB per map).
CHUNK_ROWS = 2048


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` (same parameters and state-dict keys) with the tap-wise weight gradient where it applies."""

    #: False: every pass is plain ``nn.Conv2d`` (benchmarks/step_profile.py compares the two).
    tapwise_weight_grad = True

    def forward(self, x: Tensor) -> Tensor:
        if self._tapwise(x):
            return _TapwiseConv.apply(x, self.weight, self.bias, self.dilation[0], self.padding[0])
        return super().forward(x)

    def _tapwise(self, x: Tensor) -> bool:
        k, d, p = self.kernel_size[0], self.dilation[0], self.padding
        return (Conv2d.tapwise_weight_grad and torch.is_grad_enabled() and self.weight.requires_grad
                and x.device.type == "cpu" and x.dim() == 4 and self.groups == 1
                and self.stride == (1, 1) and self.kernel_size == (k, k) and self.dilation == (d, d)
                and isinstance(p, tuple) and p == (d * (k - 1) // 2,) * 2 and k % 2 == 1
                and self.padding_mode == "zeros"
                and not torch.jit.is_tracing() and not torch.onnx.is_in_onnx_export())


class _TapwiseConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None, dilation: int,  # type: ignore[override]
                padding: int) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.dilation, ctx.padding, ctx.has_bias = dilation, padding, bias is not None
        return F.conv2d(x, weight, bias, 1, padding, dilation)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        x, weight = ctx.saved_tensors
        d, p = ctx.dilation, ctx.padding
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = torch.ops.aten.convolution_backward(
                grad, x, weight, None, [1, 1], [p, p], [d, d], False, [0, 0], 1, [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            gw = tapwise_weight_grad(grad, x, weight.shape[-1], d, p).to(memory_format=_format(weight))
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = grad.sum(dim=(0, 2, 3))
        return gx, gw, gb, None, None


def _format(t: Tensor) -> torch.memory_format:
    return torch.channels_last if t.dim() == 4 and t.is_contiguous(memory_format=torch.channels_last) \
        and not t.is_contiguous() else torch.contiguous_format


def tapwise_weight_grad(grad: Tensor, x: Tensor, k: int, d: int, p: int) -> Tensor:
    """``dW [Cout, Cin, k, k]`` of a stride-1 'same' convolution (dilation ``d``, padding ``p``) from
    ``grad [B, Cout, H, W]`` and its input ``x [B, Cin, H, W]`` (see the module docstring)."""
    b, cin, h, w = x.shape
    cout = grad.shape[1]
    hp, wp = h + 2 * p + 1, w + 2 * p
    xp = x.new_zeros(b, hp, wp, cin)
    xp[:, p:p + h, p:p + w].copy_(x.permute(0, 2, 3, 1))
    gp = grad.new_zeros(b, hp, wp, cout)
    gp[:, :h, :w].copy_(grad.permute(0, 2, 3, 1))
    xf, gf = xp.view(-1, cin), gp.view(-1, cout)
    offsets = [ky * d * wp + kx * d for ky in range(k) for kx in range(k)]
    rows = xf.shape[0] - offsets[-1]          # every output pixel lies below this
    out = grad.new_zeros(k * k, cout, cin)
    for start in range(0, rows, CHUNK_ROWS):
        end = min(rows, start + CHUNK_ROWS)
        g_t = gf[start:end].t()
        for tap, o in enumerate(offsets):
            out[tap].addmm_(g_t, xf[start + o:end + o])
    return out.view(k, k, cout, cin).permute(2, 3, 0, 1)
