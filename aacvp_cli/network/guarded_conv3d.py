"""3D convolutions for bfloat16 CPU training whose weight gradient is checked and repaired.

On Xeons with AMX, torch 2.13's oneDNN (3.12) computes the weight gradient of bf16 3D
convolutions with ``brgconv_bwd_w:avx10_1_512_amx``, which returns NaN for a batch of two or
more at some shapes (seen: 16 -> 32 stride 2 on ``(B, 16, 8, 128, 160)`` and 32 -> 32 on
``(B, 32, 4, 64, 80)``, B >= 2; the same layers with B = 1 are finite) from finite inputs and
output gradients. Every training step is then skipped. Capping oneDNN below AMX avoids it but
makes a training step about twice as slow (4.9-5.6 s against 2.5-3.2 s at batch 4, 160x128,
2 threads), so instead the weight gradient is checked: when the batched result is not finite it
is recomputed one sample at a time and summed in float32, and if that fails too, in float32.
The level that worked is remembered per shape, so a shape that always fails costs one extra
kernel once. The forward pass and the input gradient are oneDNN's, unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

#: Shape key -> first strategy to try: 0 batched bf16, 1 per-sample bf16, 2 float32.
_START_LEVEL: dict[tuple, int] = {}


def _weight_grad(grad_out, x, weight, params: tuple, level: int) -> torch.Tensor:
    stride, padding, dilation, transposed, output_padding, groups = params

    def backward_weight(g, inp, w):
        return torch.ops.aten.convolution_backward(
            g, inp, w, None, stride, padding, dilation, transposed, output_padding, groups,
            [False, True, False])[1]

    if level == 0:
        return backward_weight(grad_out, x, weight)
    if level == 1:
        total = torch.zeros(weight.shape, dtype=torch.float32, device=weight.device)
        for i in range(x.shape[0]):
            total += backward_weight(grad_out[i:i + 1], x[i:i + 1], weight).float()
        return total.to(weight.dtype)
    return backward_weight(grad_out.float(), x.float(), weight.float()).to(weight.dtype)


class _GuardedConvolution(torch.autograd.Function):
    """``aten.convolution`` without bias; backward repairs a non-finite weight gradient."""

    @staticmethod
    def forward(ctx, x, weight, params):
        ctx.save_for_backward(x, weight)
        ctx.params = params
        stride, padding, dilation, transposed, output_padding, groups = params
        return torch.ops.aten.convolution(
            x, weight, None, stride, padding, dilation, transposed, output_padding, groups)

    @staticmethod
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        params = ctx.params
        stride, padding, dilation, transposed, output_padding, groups = params
        grad_out = grad_out.contiguous(memory_format=_layout(x))
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad_out, x, weight, None, stride, padding, dilation, transposed,
                output_padding, groups, [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            key = (tuple(x.shape), tuple(weight.shape), repr(params), x.dtype)
            level = _START_LEVEL.get(key, 0)
            while True:
                grad_w = _weight_grad(grad_out, x, weight, params, level)
                if level == 2 or bool(torch.isfinite(grad_w).all()):
                    break
                level += 1
            _START_LEVEL[key] = level
        return grad_x, grad_w, None


def _layout(x: torch.Tensor) -> torch.memory_format:
    if x.dim() == 5 and x.is_contiguous(memory_format=torch.channels_last_3d) \
            and not x.is_contiguous():
        return torch.channels_last_3d
    return torch.contiguous_format


def needs_guard(x: torch.Tensor) -> bool:
    """True where the guard applies: autograd on, CPU bfloat16 autocast."""
    return (torch.is_grad_enabled() and x.device.type == "cpu"
            and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16)


def conv3d(module: nn.Conv3d | nn.ConvTranspose3d, x: torch.Tensor) -> torch.Tensor:
    """``module(x)``, through the guarded weight gradient when ``needs_guard(x)``.

    ``x``: ``(B, C_in, D, H, W)``; bias (if any) is added outside the guarded part.
    """
    if not needs_guard(x):
        return module(x)
    transposed = isinstance(module, nn.ConvTranspose3d)
    params = (list(module.stride), list(module.padding), list(module.dilation), transposed,
              list(module.output_padding) if transposed else [0, 0, 0], module.groups)
    with torch.autocast("cpu", enabled=False):
        out = _GuardedConvolution.apply(
            x.to(torch.bfloat16), module.weight.to(torch.bfloat16), params)
        if module.bias is not None:
            out = out + module.bias.to(torch.bfloat16).view(1, -1, 1, 1, 1)
    return out
