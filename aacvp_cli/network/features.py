"""The weight-shared feature extractor: 8 conv 3x3 layers and one local self-attention layer.

Channels (the paper's layout) 3 -> 64 -> 64 -> 64 -> 32 -> 32 -> 32 -> 16 -> 16, then
attention 16 -> 16 (``config.FEATURE_LAYOUTS`` holds a light one as well); every layer
followed by LeakyReLU(0.1); stride 1, so features keep the image grid (pixel-centre
convention of the input).
"""

from __future__ import annotations

import torch
from torch import nn

from aacvp_cli.config import FEATURE_LAYOUTS
from aacvp_cli.network.attention import LocalSelfAttention


class FeatureExtractor(nn.Module):
    """``(N, 3, H, W)`` normalised images -> ``(N, 16, H, W)`` features."""

    def __init__(self, heads: int = 1, attention_kernel: int = 3,
                 channels: tuple[int, ...] = FEATURE_LAYOUTS["paper"]):
        super().__init__()
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
            layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.LeakyReLU(0.1, inplace=True)]
        self.convs = nn.Sequential(*layers)
        self.attention = LocalSelfAttention(channels[-1], channels[-1], attention_kernel, heads)
        self.activation = nn.LeakyReLU(0.1, inplace=True)
        self.out_channels = channels[-1]

    @property
    def receptive_radius(self) -> int:
        """Pixels of context each output needs on every side: one per 3x3 conv + k // 2."""
        convs = sum(isinstance(m, nn.Conv2d) for m in self.convs)
        return convs + self.attention.kernel_size // 2

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.activation(self.attention(self.convs(images)))


def extract_features(
    extractor: FeatureExtractor,
    images: torch.Tensor,
    max_pixels: int | None = None,
    channels_last: bool = False,
) -> torch.Tensor:
    """``extractor(images)`` with at most about ``max_pixels`` pixels per call.

    Images are taken a few at a time, and an image larger than ``max_pixels`` in overlapping
    row chunks: each chunk carries ``receptive_radius`` extra rows above and below, cropped
    off again, so the result equals the unchunked one (zero padding and the attention mask
    only act at the true image border). Bounds the peak memory of full-resolution images
    (the 64-channel activations alone take 512 bytes per pixel). ``channels_last``: feed the
    convolutions NHWC tensors.

    Shapes: images (N, 3, H, W) -> (N, 16, H, W).
    """
    n, _, h, w = images.shape
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    if max_pixels is None or n * h * w <= max_pixels:
        return extractor(images.contiguous(memory_format=fmt))
    margin = extractor.receptive_radius
    per_call = max(1, max_pixels // (h * w))
    rows = h if per_call > 1 or h * w <= max_pixels else max(max_pixels // w - 2 * margin, 16)
    out = None
    for i in range(0, n, per_call):
        for r0 in range(0, h, rows):
            r1 = min(h, r0 + rows)
            lo, hi = max(0, r0 - margin), min(h, r1 + margin)
            chunk = images[i : i + per_call, :, lo:hi].contiguous(memory_format=fmt)
            feats = extractor(chunk)
            if out is None:
                out = feats.new_empty(n, feats.shape[1], h, w)
            out[i : i + per_call, :, r0:r1] = feats[:, :, r0 - lo : r1 - lo]
    return out
