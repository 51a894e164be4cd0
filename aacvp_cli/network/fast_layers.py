"""Inference-only forms of the network's layers: same parameters, same names, faster kernels.

``prepare_for_inference`` swaps a layer's class for one of these subclasses (no new state, so
the state dict keeps its keys). Each falls back to its parent's ``forward`` whenever autograd
is on, so nothing here can change training.

- ``FastLocalSelfAttention``: on the CPU the one-pass kernel of ``cpu_kernels`` (float32
  arithmetic, the three projections as one convolution); elsewhere, or where the kernels are
  not built, the parent's arithmetic in the same order (bitwise equal in float32 NCHW), with
  preallocated buffers, in-place products and one border mask instead of nine.
- ``FastCostRegularizer``: the same U-Net with in-place skip additions (less peak memory).
- ``FusedConvReLU3d`` / ``FusedDeconvReLU3d`` / ``OneDnnConv3d``: CPU only, float32 or the
  autocast dtype (bfloat16; the weights cast once). PyTorch's heuristic sends 3D
  convolutions with few channels or a small volume (4 -> 16, 32 -> 32 at D = 4, every
  transposed one) to a slow im2col kernel (5-15 GFLOP/s on this machine); these call oneDNN
  directly, with bias and ReLU fused (BatchNorm must be folded). In float32 the logits
  (16 -> 1), which oneDNN itself runs slowly, go to ``cpu_kernels`` where it is built.
- ``FusedConvLeakyReLU2d``: the feature extractor's 3x3 convolutions with their LeakyReLU
  fused into the same oneDNN call (CPU only; one pass over the 64-channel maps fewer).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from aacvp_cli.network import cpu_kernels
from aacvp_cli.network.attention import LocalSelfAttention
from aacvp_cli.network.features import FeatureExtractor
from aacvp_cli.network.regularization import ConvBnReLU3d, CostRegularizer, DeconvBnReLU3d


def onednn_available() -> bool:
    """Whether this torch build has the fused oneDNN convolution operators."""
    mkldnn = getattr(torch.ops, "mkldnn", None)
    return bool(
        torch.backends.mkldnn.is_available()
        and hasattr(mkldnn, "_convolution_pointwise")
        and hasattr(mkldnn, "_convolution_transpose_pointwise")
    )


def _onednn_dtype(x: torch.Tensor, conv: nn.Module) -> torch.dtype | None:
    """The dtype a fused oneDNN call runs ``conv`` in for ``x`` (the autocast dtype under CPU
    autocast, else float32), or None where the reference path must run (autograd, not the
    CPU, another dtype)."""
    if x.device.type != "cpu" or torch.is_grad_enabled() or conv.weight.dtype != torch.float32:
        return None
    if torch.is_autocast_enabled("cpu"):
        return torch.get_autocast_dtype("cpu")
    return torch.float32 if x.dtype == torch.float32 else None


def _weights_as(conv: nn.Module, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``conv``'s weight and bias in ``dtype`` (cast once and kept: inference weights are
    frozen), weight in the memory format it has."""
    if dtype == torch.float32:
        return conv.weight, conv.bias
    cached = getattr(conv, "_cast_cache", None)
    if cached is None or cached[0] != dtype:
        fmt = (torch.channels_last_3d if conv.weight.dim() == 5 else torch.channels_last) \
            if not conv.weight.is_contiguous() else torch.contiguous_format
        weight = conv.weight.detach().to(dtype).contiguous(memory_format=fmt)
        bias = None if conv.bias is None else conv.bias.detach().to(dtype)
        cached = (dtype, weight, bias)
        conv._cast_cache = cached
    return cached[1], cached[2]


def _pointwise_conv(x: torch.Tensor, conv: nn.Module, dtype: torch.dtype, attr: str,
                    scalars: list[float] | None = None) -> torch.Tensor:
    weight, bias = _weights_as(conv, dtype)
    return torch.ops.mkldnn._convolution_pointwise(
        x.to(dtype), weight, bias, list(conv.padding), list(conv.stride), list(conv.dilation),
        conv.groups, attr, scalars or [], None,
    )


class FusedConvReLU3d(ConvBnReLU3d):
    """``ConvBnReLU3d`` with its BatchNorm folded: one oneDNN conv + bias + ReLU."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dtype = _onednn_dtype(x, self[0])
        if isinstance(self[1], nn.Identity) and dtype is not None:
            return _pointwise_conv(x, self[0], dtype, "relu")
        return super().forward(x)


class FusedDeconvReLU3d(DeconvBnReLU3d):
    """``DeconvBnReLU3d`` with its BatchNorm folded: one oneDNN transposed conv + bias + ReLU."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        deconv = self[0]
        dtype = _onednn_dtype(x, deconv)
        if isinstance(self[1], nn.Identity) and dtype is not None:
            weight, bias = _weights_as(deconv, dtype)
            return torch.ops.mkldnn._convolution_transpose_pointwise(
                x.to(dtype), weight, bias, list(deconv.padding),
                list(deconv.output_padding), list(deconv.stride), list(deconv.dilation),
                deconv.groups, "relu", [], None,
            )
        return super().forward(x)


class OneDnnConv3d(nn.Conv3d):
    """``nn.Conv3d`` (zero padding) through oneDNN in CPU inference; a 3x3x3 one with a single
    output channel (the U-Net's logits) in float32 through ``cpu_kernels.conv3d_single``
    instead, where oneDNN is slowest (about 9 GFLOP/s against 90 for 16 -> 16 here)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dtype = _onednn_dtype(x, self)
        if self.padding_mode == "zeros" and dtype is not None:
            if dtype == torch.float32 and self._same_size_output() \
                    and cpu_kernels.conv3d_single_applicable(x, self.weight):
                return cpu_kernels.conv3d_single(x, self.weight, self.bias)
            return _pointwise_conv(x, self, dtype, "none")
        return super().forward(x)

    def _same_size_output(self) -> bool:
        """Padding 1, stride 1, no dilation or groups: what the weight's shape cannot tell
        ``conv3d_single_applicable``."""
        return (self.groups == 1 and self.padding == (1, 1, 1) and self.stride == (1, 1, 1)
                and self.dilation == (1, 1, 1))


class FusedConvLeakyReLU2d(nn.Conv2d):
    """``nn.Conv2d`` followed by LeakyReLU (``negative_slope``) as one oneDNN call in CPU
    inference; the LeakyReLU module after it becomes an ``nn.Identity``."""

    negative_slope = 0.1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dtype = _onednn_dtype(x, self)
        if self.padding_mode == "zeros" and dtype is not None:
            return _pointwise_conv(x, self, dtype, "leaky_relu", [self.negative_slope])
        return F.leaky_relu(super().forward(x), self.negative_slope)


def fuse_conv_leaky_relu(sequence: nn.Sequential) -> None:
    """In place: every ``Conv2d, LeakyReLU`` pair of ``sequence`` becomes
    ``FusedConvLeakyReLU2d, Identity`` (same parameters and state-dict keys)."""
    for i in range(len(sequence) - 1):
        conv, act = sequence[i], sequence[i + 1]
        if type(conv) is nn.Conv2d and isinstance(act, nn.LeakyReLU):
            conv.__class__ = FusedConvLeakyReLU2d
            conv.negative_slope = act.negative_slope
            sequence[i + 1] = nn.Identity()


def outside_image(kernel: int, height: int, width: int, device) -> torch.Tensor:
    """(k*k, H, W) bool: neighbour ``n = a * k + b`` of pixel ``(y, x)`` lies outside the image."""
    pad = kernel // 2
    offsets = torch.arange(kernel, device=device)[:, None] - pad
    rows = torch.arange(height, device=device)[None] + offsets  # (k, H)
    cols = torch.arange(width, device=device)[None] + offsets  # (k, W)
    row_out = (rows < 0) | (rows >= height)
    col_out = (cols < 0) | (cols >= width)
    return (row_out[:, None, :, None] | col_out[None, :, None, :]).view(-1, height, width)


class FastLocalSelfAttention(LocalSelfAttention):
    """``LocalSelfAttention`` without autograd: same arithmetic, fewer temporaries."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().forward(x)
        if cpu_kernels.attention_applicable(x, self.out_channels, self.kernel_size,
                                            self.heads):  # one pass per pixel
            weight = torch.cat([self.query.weight, self.key.weight, self.value.weight])
            qkv = F.conv2d(x, weight)
            return cpu_kernels.local_attention(qkv, self.relative_embedding(),
                                               self.kernel_size, self.heads)
        x = x.contiguous()  # NCHW: the neighbour loops are 1.5-2x slower on NHWC tensors
        b, _, h, w = x.shape
        k, heads, c = self.kernel_size, self.heads, self.out_channels
        cg, pad = c // heads, k // 2
        q = self.query(x).view(b, heads, cg, h, w)
        keys = F.pad(self.key(x), (pad, pad, pad, pad))
        values = F.pad(self.value(x), (pad, pad, pad, pad))
        rel = self.relative_embedding().view(heads, cg, k, k).to(q.dtype)
        logits = q.new_empty(b, heads, k * k, h, w)
        scratch = torch.empty_like(q)
        for n in range(k * k):
            a, bb = divmod(n, k)
            key = keys[:, :, a : a + h, bb : bb + w].unflatten(1, (heads, cg))
            torch.add(key, rel[None, :, :, a, bb, None, None], out=scratch)
            scratch.mul_(q)
            torch.sum(scratch, dim=2, out=logits[:, :, n])
        logits.masked_fill_(outside_image(k, h, w, x.device), float("-inf"))
        weights = torch.softmax(logits.float(), dim=2).to(q.dtype)
        out = torch.zeros_like(q)
        for n in range(k * k):
            a, bb = divmod(n, k)
            value = values[:, :, a : a + h, bb : bb + w].unflatten(1, (heads, cg))
            torch.mul(weights[:, :, n, None], value, out=scratch)
            out.add_(scratch)
        return out.reshape(b, c, h, w)


class FastCostRegularizer(CostRegularizer):
    """``CostRegularizer`` without autograd: skips added in place and dropped when used, so
    one full-resolution 16-channel volume fewer is alive at the peak."""

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().forward(volume)
        d, h, w = volume.shape[-3:]
        pads = [(-s) % 4 for s in (w, h, d)]
        if any(pads):
            volume = F.pad(volume, (0, pads[0], 0, pads[1], 0, pads[2]), mode="replicate")
        skip0 = self.conv0a(self.conv0(volume))
        del volume
        skip1 = self.conv2a(self.conv2(self.conv1(skip0)))
        x = self.conv4a(self.conv4(self.conv3(skip1)))
        x = self.conv5(x).add_(skip1)
        del skip1
        x = self.conv6(x).add_(skip0)
        del skip0
        return self.prob(x)[:, 0, :d, :h, :w]


def swap_fast_layers(model: nn.Module, onednn_3d: bool = True) -> nn.Module:
    """Give the attention layers and the regulariser (and, with ``onednn_3d``, every 3D conv
    block) their fast inference classes, in place. Parameters, buffers and names are untouched.
    """
    swaps = [(LocalSelfAttention, FastLocalSelfAttention), (CostRegularizer, FastCostRegularizer)]
    if onednn_3d and onednn_available():
        swaps += [(ConvBnReLU3d, FusedConvReLU3d), (DeconvBnReLU3d, FusedDeconvReLU3d),
                  (nn.Conv3d, OneDnnConv3d)]
        for module in model.modules():
            if type(module) is FeatureExtractor:
                fuse_conv_leaky_relu(module.convs)
    for module in model.modules():
        for base, fast in swaps:
            if type(module) is base:
                module.__class__ = fast
                break
    return model
