"""Loss and validation metrics.

The loss is the paper's Eq. 10 with smooth-L1 instead of L1, summed over levels, on valid
pixels. Depth errors are measured in a unit chosen per level (``LOSS_UNITS``), so that scenes of
any metric scale and depth range weigh the same:

- ``planes`` (default): each level in the spacing of its own hypotheses at the pixel: the
  coarse level in coarse planes (uniform in depth or in inverse depth, as the planes were
  placed), every finer level in its residual plane step (about one pixel of epipolar motion).
  An error of one unit is then one plane: what the level can resolve, near or far.
- ``relative``: ``|d - d_gt| / d_gt`` in percent, at every level (the unit of AbsRel).
- ``range``: the linear coarse plane spacing ``(dmax - dmin) / M`` at every level (sessions
  1-5; it leaves the near pixels of wide ranges in smooth-L1's flat quadratic zone).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from aacvp_cli.training.config import GT_BLOCK_TOLERANCE, LOSS_UNITS


def depth_pyramid(depth: torch.Tensor, levels: int,
                  tolerance: float = GT_BLOCK_TOLERANCE) -> list[torch.Tensor]:
    """Ground truth per level, finest first: 2x2 means of valid, consistent blocks (else 0).

    Shapes: depth (B, H, W) with H, W multiples of ``2**levels``. A block is kept when all four
    depths are valid and agree within ``tolerance`` (relative), so depth edges are not blurred.
    Convention: pixel-centre, so a 2x2 block's mean sits at the coarse pixel's centre.
    """
    out = [depth]
    for _ in range(levels):
        d = out[-1][:, None]
        valid = (d > 0).float()
        mean = F.avg_pool2d(d, 2)
        all_valid = F.avg_pool2d(valid, 2) > 0.999
        spread = F.max_pool2d(d, 2) + F.max_pool2d(-d, 2)  # max - min
        ok = all_valid & (spread <= tolerance * mean)
        out.append(torch.where(ok, mean, torch.zeros_like(mean))[:, 0])
    return out


def sparse_depth_pyramid(depth: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """Sparse ground truth per level, finest first: the mean of the valid depths of each 2x2
    block (0 where the block has none).

    Shapes: depth (B, H, W), H, W multiples of ``2**levels``. For maps that hold a few scattered
    points (sparse SfM points): a block rarely holds two, so nothing is averaged across edges.
    """
    out = [depth]
    for _ in range(levels):
        d = out[-1][:, None]
        valid = (d > 0).float()
        total, count = F.avg_pool2d(d * valid, 2), F.avg_pool2d(valid, 2)
        out.append(torch.where(count > 0, total / count.clamp(min=1e-9),
                               torch.zeros_like(total))[:, 0])
    return out


def ground_truth_pyramid(depth: torch.Tensor, sparse: torch.Tensor | None, levels: int,
                         tolerance: float = GT_BLOCK_TOLERANCE) -> list[torch.Tensor]:
    """Per sample, :func:`depth_pyramid` (dense maps) or :func:`sparse_depth_pyramid`
    (``sparse`` True). Shapes: depth (B, H, W), sparse (B,) bool or None (all dense)."""
    dense = depth_pyramid(depth, levels, tolerance)
    if sparse is None or not bool(sparse.any()):
        return dense
    points = sparse_depth_pyramid(depth, levels)
    pick = sparse.view(-1, 1, 1)
    return [torch.where(pick, p, d) for p, d in zip(points, dense, strict=True)]


def plane_units(target: torch.Tensor, hypotheses: torch.Tensor | None, coarse: bool,
                inverse: bool, depth_min: torch.Tensor, depth_max: torch.Tensor,
                coarse_planes: int = 48) -> torch.Tensor:
    """Per-pixel depth spacing of a level's hypotheses at the true depth (B, H, W), detached.

    Shapes: target (B, H, W); hypotheses (B, D, H', W') with H' >= H, W' >= W (padded levels
    are cropped; not needed for the coarse level); depth_min/max (B,). ``coarse_planes``
    inverse-depth planes are ``Delta(1/d)`` apart, which at depth ``d`` is ``d^2 Delta(1/d)``;
    residual planes are one step apart at their centre depth, rescaled to the true depth.
    """
    h, w = target.shape[-2:]
    if coarse:
        num = coarse_planes
        lo, hi = depth_min[:, None, None].float(), depth_max[:, None, None].float()
        if inverse:
            spacing = target.square() * (1.0 / lo - 1.0 / hi) / (num - 1)
        else:
            spacing = ((hi - lo) / (num - 1)).expand_as(target)
    else:
        # The residual step is one pixel of epipolar motion at the upsampled (predicted) depth
        # d_up, and one pixel spans a depth that grows as d^2: at the true depth it is
        # step * (d_gt / d_up)^2. Without that factor, pixels predicted too far would count
        # in larger units, and the loss would reward predicting far.
        hyp = hypotheses[:, :, :h, :w]
        step = (hyp[:, -1] - hyp[:, 0]) / (hyp.shape[1] - 1)
        centre = hyp.mean(1).clamp(min=1e-9)
        spacing = step * (target / centre).square()
    return spacing.detach().clamp(min=1e-4 * target.detach().clamp(min=1e-9))


def multilevel_loss(
    depths: list[torch.Tensor], gt: list[torch.Tensor], depth_min: torch.Tensor,
    depth_max: torch.Tensor, coarse_planes: int = 48, units: str = "planes",
    hypotheses: list[torch.Tensor] | None = None, inverse: bool = True,
) -> tuple[torch.Tensor, list[float]]:
    """Sum over levels of mean smooth-L1 of the depth error in ``units`` (see the module).

    Shapes: depths, gt: per level (B, H_l, W_l), finest first; depth_min/max (B,);
    hypotheses: per level (B, D_l, H_l, W_l), finest first (needed for ``planes``); inverse:
    whether the coarse planes were uniform in inverse depth. Returns the loss and the
    per-level values (finest first).
    """
    if units not in LOSS_UNITS:
        raise ValueError(f"loss units must be one of {LOSS_UNITS}, not {units!r}")
    if units == "planes" and hypotheses is None:
        raise ValueError("loss units 'planes' need the hypotheses of every level")
    spacing = ((depth_max - depth_min) / coarse_planes).clamp(min=1e-9)[:, None, None]
    total, parts = depths[0].new_zeros(()), []
    coarsest = len(depths) - 1
    for level, (pred, target) in enumerate(zip(depths, gt, strict=True)):
        valid = target > 0
        if not valid.any():
            parts.append(0.0)
            continue
        if units == "planes":
            unit = plane_units(target, hypotheses[level], level == coarsest, inverse,
                               depth_min, depth_max, coarse_planes)
        elif units == "relative":
            unit = 0.01 * target.clamp(min=1e-9)
        else:
            unit = spacing.expand_as(target)
        err = F.smooth_l1_loss(pred[valid] / unit[valid], target[valid] / unit[valid])
        total = total + err
        parts.append(float(err.detach()))
    return total, parts


def plane_classification_loss(
    prob: torch.Tensor, target: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor,
    inverse: bool = True,
) -> torch.Tensor:
    """Cross-entropy of the coarse plane probabilities against the true depth's plane.

    The target is "two-hot": the true depth's fractional plane index ``t`` (uniform in inverse
    depth or in depth, as the planes were placed) puts ``1 - frac(t)`` on plane ``floor(t)`` and
    ``frac(t)`` on the next, so its expectation is the true depth. Unlike the regression of the
    expected depth, it penalises a probability split between two surfaces (the expectation of a
    foreground and a background mode lands between them) and rewards one sharp mode.

    Shapes: prob (B, D, H', W') with H' >= H, W' >= W (softmax over D; padded levels are
    cropped); target (B, H, W), 0 where unknown; depth_min/max (B,). Returns the mean over
    valid pixels (0 when there are none).
    """
    h, w = target.shape[-2:]
    prob = prob[:, :, :h, :w]
    num = prob.shape[1]
    lo, hi = depth_min[:, None, None].float(), depth_max[:, None, None].float()
    valid = target > 0
    if not valid.any():
        return prob.new_zeros(())
    safe = target.clamp(min=1e-9)
    if inverse:
        position = (1.0 / lo - 1.0 / safe) / (1.0 / lo - 1.0 / hi)
    else:
        position = (safe - lo) / (hi - lo)
    index = (position * (num - 1)).clamp(0.0, num - 1)
    below = index.floor().clamp(max=num - 2)  # the last plane: weight 1 on "below + 1"
    upper = index - below
    log_prob = torch.log(prob.float().clamp(min=1e-8))
    low = log_prob.gather(1, below.long()[:, None])[:, 0]
    high = log_prob.gather(1, below.long()[:, None] + 1)[:, 0]
    nll = -((1.0 - upper) * low + upper * high)
    return nll[valid].mean()


def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, depth_min: torch.Tensor,
                  depth_max: torch.Tensor) -> dict[str, float]:
    """AbsRel, share within 1% relative depth, share within 1% of the depth range.

    Shapes: pred, gt (B, H, W); pixels with gt > 0 count.
    """
    valid = gt > 0
    err = (pred - gt).abs()[valid]
    rel = err / gt[valid]
    span = (depth_max - depth_min)[:, None, None].expand_as(gt)[valid]
    return {
        "abs_rel": float(rel.mean()),
        "within_1pct": float((rel < 0.01).float().mean()),
        "within_1pct_range": float((err < 0.01 * span).float().mean()),
    }
