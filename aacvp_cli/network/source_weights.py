"""Learned per-pixel source weights for the cost volume (visibility-aware aggregation).

The paper averages the group-wise correlation over the sources (Eq. 7). Where only one of
four sources sees a pixel, the three that do not dilute its match: on held-out synthetic views
those pixels carry most of the error (``benchmarks/results_breakdown.md``). Here each source's
own correlation volume says, per reference pixel, how clearly it matches anywhere along the
ray (the prominence of its peak over the hypotheses, per group, and the share of hypotheses that
land inside the source); a small 2D network turns that into a logit, and the volume is the
mean weighted by ``exp(logit)``. The last layer starts at zero, so a network initialised from
weights trained with the plain mean computes exactly that mean until training moves it.
"""

from __future__ import annotations

import torch
from torch import nn

#: Logits are squashed into (-LOGIT_BOUND, LOGIT_BOUND): weights within a factor e**8.
LOGIT_BOUND = 4.0


class SourceWeighting(nn.Module):
    """Logit of one source's weight at every reference pixel, from its correlation volume."""

    def __init__(self, groups: int, hidden: int = 16):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(groups + 1, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 1, 3, padding=1),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, correlation: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Shapes: correlation (B, G, D, H, W), 0 where the source does not see the sample;
        mask (B, D, H, W) in {0, 1} (the sample lands inside the source) -> (B, 1, 1, H, W)
        logits in (-LOGIT_BOUND, LOGIT_BOUND), broadcastable over the volume.
        """
        raw = self.net(peak_features(correlation, mask))
        return (LOGIT_BOUND * torch.tanh(raw / LOGIT_BOUND))[:, :, None]


def initial_weighting_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The ``source_weighting.`` entries of ``model``'s state dict, for a model just built
    (not loaded): the weighting as initialised, whose zero last layer makes the plain mean.
    Weights trained without source weights join a network with them through these."""
    return {k: v for k, v in model.state_dict().items() if k.startswith("source_weighting.")}


def peak_features(correlation: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per pixel: how far each group's peak correlation over the valid hypotheses stands above
    its mean, in units of its root mean square (scale-free, so feature magnitudes do not
    matter, and stable where the ray is nearly flat), and the share of valid hypotheses.

    Shapes: correlation (B, G, D, H, W), 0 where ``mask`` is 0; mask (B, D, H, W) ->
    (B, G + 1, H, W) float32. One hypothesis at a time (no volume-sized temporaries; in place
    without autograd): the same values as reductions over the whole volume, 2-4x faster.
    """
    valid = mask.float()
    seen = valid.sum(1, keepdim=True)  # (B, 1, H, W): planes inside the source
    count = seen.clamp(min=1.0)
    inplace = not torch.is_grad_enabled()
    total = square = peak = None
    for d in range(correlation.shape[2]):
        x = correlation[:, :, d].float()  # (B, G, H, W)
        inside = torch.where(valid[:, d, None] > 0, x, float("-inf"))
        if total is None:
            total, square, peak = x.clone(), x.square(), inside
        elif inplace:
            total.add_(x)
            square.addcmul_(x, x)
            torch.maximum(peak, inside, out=peak)
        else:
            total, square, peak = total + x, square + x.square(), torch.maximum(peak, inside)
    mean = total / count
    rms = (square / count + 1e-12).sqrt()  # finite gradient where the ray is all zero
    peak = torch.where(torch.isfinite(peak), peak, mean)
    prominence = (peak - mean) / rms  # in [0, sqrt(D)); 0 on a flat ray
    return torch.cat([prominence, seen / correlation.shape[2]], dim=1)
