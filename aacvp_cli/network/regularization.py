"""The 3D U-Net cost regulariser shared by every level (CVP-MVSNet layout).

Encoder 16, 16, stride-2 32, 32, 32, stride-2 64, 64, 64 (Conv3d 3x3x3 + BatchNorm + ReLU),
decoder by transposed convolutions with additive skips, then 1-channel logits.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from aacvp_cli.network.guarded_conv3d import conv3d


class _GuardedConvBnReLU(nn.Sequential):
    """(convolution, BatchNorm3d, ReLU) whose convolution goes through ``guarded_conv3d``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self[2](self[1](conv3d(self[0], x)))


class ConvBnReLU3d(_GuardedConvBnReLU):
    """Conv3d 3x3x3 (no bias) + BatchNorm3d + ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__(
            nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm3d(c_out),
            nn.ReLU(inplace=True),
        )


class DeconvBnReLU3d(_GuardedConvBnReLU):
    """ConvTranspose3d 3x3x3 stride 2 (no bias) + BatchNorm3d + ReLU: doubles D, H, W."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__(
            nn.ConvTranspose3d(c_in, c_out, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(c_out),
            nn.ReLU(inplace=True),
        )


class CostRegularizer(nn.Module):
    """``(B, C_in, D, H, W)`` cost volume -> ``(B, D, H, W)`` logits over the hypotheses.

    D, H and W of any size: the volume is replicate-padded to multiples of 4 and cropped back.
    """

    def __init__(self, in_channels: int = 4):
        super().__init__()
        self.conv0 = ConvBnReLU3d(in_channels, 16)
        self.conv0a = ConvBnReLU3d(16, 16)
        self.conv1 = ConvBnReLU3d(16, 32, stride=2)
        self.conv2 = ConvBnReLU3d(32, 32)
        self.conv2a = ConvBnReLU3d(32, 32)
        self.conv3 = ConvBnReLU3d(32, 64, stride=2)
        self.conv4 = ConvBnReLU3d(64, 64)
        self.conv4a = ConvBnReLU3d(64, 64)
        self.conv5 = DeconvBnReLU3d(64, 32)
        self.conv6 = DeconvBnReLU3d(32, 16)
        self.prob = nn.Conv3d(16, 1, 3, padding=1)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        d, h, w = volume.shape[-3:]
        pads = [(-s) % 4 for s in (w, h, d)]
        if any(pads):
            volume = F.pad(volume, (0, pads[0], 0, pads[1], 0, pads[2]), mode="replicate")
        skip0 = self.conv0a(self.conv0(volume))
        skip1 = self.conv2a(self.conv2(self.conv1(skip0)))
        # bf16 CPU training: every convolution checks its weight gradient (guarded_conv3d).
        x = self.conv4a(self.conv4(self.conv3(skip1)))
        x = skip1 + self.conv5(x)
        x = skip0 + self.conv6(x)
        return conv3d(self.prob, x)[:, 0, :d, :h, :w]


def _conv_blocks(regularizer: CostRegularizer) -> list[_GuardedConvBnReLU]:
    return [m for m in regularizer.children() if isinstance(m, _GuardedConvBnReLU)]


def tied_copy(regularizer: CostRegularizer) -> CostRegularizer:
    """A regulariser that shares every convolution of ``regularizer`` (the same modules, so the
    same weights and gradients) but has BatchNorm layers of its own (statistics and affine).

    The residual levels run through it, so their BatchNorm statistics are not mixed with those
    of the coarse plane sweep; ``untie`` makes the convolutions independent copies again.
    """
    other = copy.deepcopy(regularizer)
    for mine, theirs in zip(_conv_blocks(other), _conv_blocks(regularizer), strict=True):
        mine[0] = theirs[0]
    other.prob = regularizer.prob
    return other


def untie(regularizer: CostRegularizer) -> CostRegularizer:
    """Give ``regularizer`` private copies of its (possibly shared) convolutions, in place.

    Needed before ``fold_batchnorm``, which rewrites the convolution weights.
    """
    for block in _conv_blocks(regularizer):
        block[0] = copy.deepcopy(block[0])
    regularizer.prob = copy.deepcopy(regularizer.prob)
    return regularizer


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every (Conv3d | ConvTranspose3d, BatchNorm3d) pair into the convolution, in place.

    For inference only (the module must be in eval mode): the BatchNorm becomes Identity and
    the convolution gets the equivalent weights and bias.
    """
    for child in module.modules():
        if not isinstance(child, nn.Sequential) or len(child) < 2:
            continue
        conv, bn = child[0], child[1]
        convolution = isinstance(conv, nn.Conv3d | nn.ConvTranspose3d)
        if not isinstance(bn, nn.BatchNorm3d) or not convolution:
            continue
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        shape = (1, -1, 1, 1, 1) if isinstance(conv, nn.ConvTranspose3d) else (-1, 1, 1, 1, 1)
        conv.weight = nn.Parameter((conv.weight * scale.view(shape)).detach())
        bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
        conv.bias = nn.Parameter((bn.bias + (bias - bn.running_mean) * scale).detach())
        child[1] = nn.Identity()
    return module
