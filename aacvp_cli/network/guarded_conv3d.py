"""3D convolutions for bfloat16 CPU training whose weight gradient is checked and repaired.

oneDNN's (3.12, torch 2.13) bf16 weight gradient of 3D convolutions is wrong at some shapes,
in two ways seen so far, from finite inputs and output gradients:

- on Xeons with AMX (``brgconv_bwd_w:avx10_1_512_amx``), NaN for a batch of two or more
  (16 -> 32 stride 2 on ``(B, 16, 8, 128, 160)``, 32 -> 32 on ``(B, 32, 4, 64, 80)``; the
  same layers with B = 1 are finite): every training step was skipped;
- on the AMD EPYC with avx512_bf16 (no AMX), finite garbage (53-59 % of the entries off,
  up to 1e35) for every volume of depth 2, any channel count (through autograd even at batch
  1; the per-sample weight-only call here agreed to 0.8 % in 10 draws of 10): the U-Net's
  deepest level on the 8-plane residual volumes. Most steps then had an
  infinite gradient norm (skipped) and the others were clipped by garbage, with Adam
  walking the two 64 -> 64 convolutions at random (found in session 26; the rest agree with
  float32 to 0.5 %).

Capping oneDNN below AMX avoids the first but makes a step about twice as slow, so instead the
weight gradient is checked. The first time a shape is seen, the batched bf16 result is compared
with float32 (and, if it disagrees, the per-sample bf16 sum); the first that agrees within
``AGREEMENT`` of the largest entry is remembered for that shape, float32 when neither does.
Later calls keep the remembered strategy and still step down when a result is not finite.
The forward pass and the input gradient are oneDNN's, unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

#: Largest difference from float32, relative to its largest entry, a bf16 weight gradient may
#: have on its first-use check (bf16 rounding gives about 0.005 on the U-Net's layers).
AGREEMENT = 0.05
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
        layout = _layout(x)
        grad_out = grad_out.contiguous(memory_format=layout)
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad_out, x, weight, None, stride, padding, dilation, transposed,
                output_padding, groups, [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            key = (tuple(x.shape), tuple(weight.shape), repr(params), x.dtype, layout)
            if key not in _START_LEVEL:
                level, grad_w = _first_use(grad_out, x, weight, params)
                if level is not None:
                    _START_LEVEL[key] = level
            else:
                level = _START_LEVEL[key]
                while True:
                    grad_w = _weight_grad(grad_out, x, weight, params, level)
                    if level == 2 or bool(torch.isfinite(grad_w).all()):
                        break
                    level += 1
                _START_LEVEL[key] = level
        return grad_x, grad_w, None


def _first_use(grad_out, x, weight, params) -> tuple[int | None, torch.Tensor]:
    """The first strategy whose weight gradient agrees with float32 here, and that gradient
    (None and the float32 one when that is all zero: nothing to judge by, check next time)."""
    exact = _weight_grad(grad_out, x, weight, params, 2)
    scale = float(exact.float().abs().max())
    if scale == 0.0:
        return None, exact
    for level in (0, 1):
        grad_w = _weight_grad(grad_out, x, weight, params, level)
        difference = float((grad_w.float() - exact.float()).abs().max())
        if difference <= AGREEMENT * scale:  # False for NaN
            return level, grad_w
    return 2, exact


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
