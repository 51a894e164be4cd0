"""Self-supervision from the images themselves: photometric consistency and smoothness.

A correct reference depth warps every source image onto the reference. The error of a source
at a pixel is ``alpha * (1 - SSIM) / 2 + (1 - alpha) * |I_ref - I_src->ref|`` (3 x 3 SSIM,
mean over the colour channels), and each pixel takes the best source that sees it, so a pixel
occluded in one source is not punished for it; pixels whose projection leaves every source
image (or falls behind it) do not count. Edge-aware smoothness (first derivatives of the
mean-normalised inverse depth, weighted by ``exp(-|dI|)``) carries depth across texture-less
regions. Both are standard in self-supervised depth (Monodepth2; self-supervised CVP-MVSNet).

Convention: COLMAP pixels, as ``geometry.warping.warp_features`` (pixel centres at ``u + 0.5``,
``grid_sample(align_corners=False)``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from aacvp_cli.geometry.warping import warp_features

SSIM_WEIGHT = 0.85


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM over 3 x 3 windows (reflect padding): (B, C, H, W) in [-1, 1]."""
    c1, c2 = 0.01**2, 0.03**2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    var_x = F.avg_pool2d(x * x, 3, 1) - mu_x.square()
    var_y = F.avg_pool2d(y * y, 3, 1) - mu_y.square()
    cov = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * cov + c2)
    den = (mu_x.square() + mu_y.square() + c1) * (var_x + var_y + c2)
    return num / den


def photometric_error(ref: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """(B, H, W): ``alpha (1 - SSIM) / 2 + (1 - alpha) L1``, mean over channels.

    Shapes: ref, warped (B, 3, H, W) in [0, 1].
    """
    structure = ((1 - ssim(ref, warped)) / 2).clamp(0, 1).mean(1)
    return SSIM_WEIGHT * structure + (1 - SSIM_WEIGHT) * (ref - warped).abs().mean(1)


def photometric_loss(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                     depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean over pixels of the best source's photometric error at ``depth``, and the mask.

    Shapes: images (B, V, 3, H, W) in [0, 1], reference at index 0; K (B, V, 3, 3) of those
    images; cam_from_world (B, V, 4, 4); depth (B, H, W) of the reference at the image size ->
    (loss scalar, valid (B, H, W) bool: some source sees the pixel).
    """
    ref = images[:, 0]
    ref_from_world = cam_from_world[:, 0]
    best, valid = None, None
    for s in range(1, images.shape[1]):
        src_from_ref = cam_from_world[:, s] @ torch.linalg.inv(ref_from_world)
        warped, mask = warp_features(images[:, s], K[:, 0], K[:, s], src_from_ref,
                                     depth[:, None])
        error = photometric_error(ref, warped[:, :, 0])
        error = torch.where(mask[:, 0], error, torch.full_like(error, float("inf")))
        best = error if best is None else torch.minimum(best, error)
        valid = mask[:, 0] if valid is None else valid | mask[:, 0]
    if not bool(valid.any()):
        return depth.new_zeros(()), valid
    return best[valid].mean(), valid


def self_supervised_loss(batch: dict, depth: torch.Tensor, photometric: float,
                         smoothness: float) -> torch.Tensor:
    """``photometric * photometric_loss + smoothness * smoothness_loss`` of a training batch
    (each term only when its weight is positive).

    Shapes: batch as ``training.train.collate`` makes it (``images`` (B, V, 3, H, W), ``K``,
    ``cam_from_world``); depth (B, H, W) of the reference at the image size.
    """
    total = depth.new_zeros(())
    if photometric > 0:
        photo, _ = photometric_loss(batch["images"], batch["K"], batch["cam_from_world"], depth)
        total = total + photometric * photo
    if smoothness > 0:
        total = total + smoothness * smoothness_loss(depth, batch["images"][:, 0])
    return total


def smoothness_loss(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of the mean-normalised inverse depth.

    Shapes: depth (B, H, W) > 0; image (B, 3, H, W) -> scalar. Scale-free: multiplying the
    depth by a constant does not change it.
    """
    inv = 1.0 / depth.clamp(min=1e-6)
    inv = inv / inv.mean(dim=(1, 2), keepdim=True).clamp(min=1e-9)
    dx, dy = (inv[:, :, 1:] - inv[:, :, :-1]).abs(), (inv[:, 1:] - inv[:, :-1]).abs()
    ix = (image[..., 1:] - image[..., :-1]).abs().mean(1)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()
