"""Cost volumes: group-wise correlation averaged over the source views that see the point
(the paper's Eq. 6-7), or the variance of the features (the CVP-MVSNet baseline).
"""

from __future__ import annotations

import torch

from aacvp_cli.geometry.warping import warp_features
from aacvp_cli.network import cpu_kernels
from aacvp_cli.network.source_weights import SourceWeighting


def group_correlation(
    ref: torch.Tensor, warped: torch.Tensor, groups: int, inplace: bool = False
) -> torch.Tensor:
    """Mean over each group's channels of ``ref * warped``.

    ``inplace``: multiply into ``warped`` (no copy of the largest tensor; without autograd).
    Shapes: ref (B, C, H, W), warped (B, C, D, H, W) -> (B, G, D, H, W).
    """
    b, c, d, h, w = warped.shape
    ref = ref.view(b, groups, c // groups, 1, h, w)
    warped = warped.view(b, groups, c // groups, d, h, w)
    prod = warped.mul_(ref) if inplace else ref * warped
    return prod.mean(dim=2)


def build_cost_volume(
    ref_features: torch.Tensor,
    src_features: list[torch.Tensor],
    K_ref: torch.Tensor,
    K_src: list[torch.Tensor],
    src_from_ref: list[torch.Tensor],
    depth: torch.Tensor,
    groups: int = 4,
    mode: str = "gwc",
    offset: tuple[int, int] = (0, 0),
    source_weighting: SourceWeighting | None = None,
) -> torch.Tensor:
    """The aggregated cost volume of one level (one source warped at a time, to bound memory).

    Shapes: ref_features (B, C, H, W) (the reference tile); src_features S x (B, C, Hs, Ws);
    K_ref (B, 3, 3); K_src S x (B, 3, 3); src_from_ref S x (B, 4, 4); depth (B, D, H, W) ->
    ``gwc``: (B, G, D, H, W) averaged over the sources that see each sample (0 where none does);
    ``variance``: (B, C, D, H, W) variance over the reference and the sources that see it.

    ``source_weighting`` (``gwc`` only): the mean is weighted per source and reference pixel by
    ``exp`` of the module's logit (``source_weights.py``); without it, every source counts once.

    Convention: pixel-centre; ``offset`` is the tile's top-left pixel in the reference image.
    Without autograd on the CPU, ``gwc`` goes through the fused kernel of ``cpu_kernels``
    where it is built (same values up to float rounding, ``channels_last_3d`` memory).
    """
    if mode == "gwc" and cpu_kernels.gwc_applicable(ref_features, src_features, groups):
        return cpu_kernels.gwc_volume(ref_features, src_features, K_ref, K_src, src_from_ref,
                                      depth, groups, offset, source_weighting)
    if source_weighting is not None and mode != "gwc":
        raise ValueError("source weighting needs the gwc cost volume")
    total, count, square = None, None, None
    inplace = not torch.is_grad_enabled()  # accumulate in place: no autograd to keep inputs for
    for feat, k_src, pose in zip(src_features, K_src, src_from_ref, strict=True):
        warped, mask = warp_features(feat, K_ref, k_src, pose, depth, offset)
        mask = mask.unsqueeze(1).to(warped.dtype)  # (B, 1, D, H, W)
        if mode == "gwc":
            term = group_correlation(ref_features, warped, groups, inplace)
            term = term.mul_(mask) if inplace else term * mask
            if source_weighting is not None:
                weight = source_weighting(term, mask[:, 0]).exp()  # (B, 1, 1, H, W)
                term = term.mul_(weight) if inplace else term * weight
                mask = mask * weight
        elif mode == "variance":
            term = warped * mask
            sq = warped.square() * mask
            square = sq if square is None else square + sq
        else:
            raise ValueError(f"unknown cost volume mode {mode!r}")
        if total is None:
            total, count = term, mask
        elif inplace:
            total.add_(term)
            count.add_(mask)
        else:
            total, count = total + term, count + mask
        del warped
    if mode == "gwc":  # 0 where no source sees the sample (the weights are positive)
        count = torch.where(count > 0, count, torch.ones_like(count))
        return total.div_(count) if inplace else total / count
    ref = ref_features.unsqueeze(2)
    n = count + 1.0
    mean = (total + ref) / n
    return (square + ref.square()) / n - mean.square()
