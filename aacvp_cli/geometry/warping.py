"""Warping source features into the reference frustum at per-pixel depth hypotheses.

Convention: COLMAP pixels; a reference pixel ``(x, y)`` (integer index, plus the tile offset)
has centre ``(x + 0.5, y + 0.5)``; source coordinates ``u`` map to ``grid_sample``'s
``2u / W - 1`` with ``align_corners=False``, so grids and sampling agree exactly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def relative_projection(
    K_ref: torch.Tensor, K_src: torch.Tensor, src_from_ref: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rot, trans)`` with ``p_src ~ rot @ p_ref * d + trans`` for pixel ``p_ref`` at depth ``d``.

    Shapes: ``K_ref, K_src`` (B, 3, 3); ``src_from_ref`` (B, 4, 4) -> rot (B, 3, 3),
    trans (B, 3, 1).
    """
    rot = K_src @ src_from_ref[:, :3, :3] @ torch.linalg.inv(K_ref)
    trans = K_src @ src_from_ref[:, :3, 3:4]
    return rot, trans


def reference_rays(
    rot: torch.Tensor, height: int, width: int, offset: tuple[int, int] = (0, 0)
) -> torch.Tensor:
    """``rot @ p`` for every reference pixel centre: (B, 3, H*W).

    Convention: pixel centres ``(x + 0.5 + offset_x, y + 0.5 + offset_y)``.
    """
    y, x = torch.meshgrid(
        torch.arange(height, device=rot.device, dtype=rot.dtype) + 0.5 + offset[1],
        torch.arange(width, device=rot.device, dtype=rot.dtype) + 0.5 + offset[0],
        indexing="ij",
    )
    pix = torch.stack([x.reshape(-1), y.reshape(-1), torch.ones_like(x).reshape(-1)])
    return rot @ pix


def project_hypotheses(
    rays: torch.Tensor, trans: torch.Tensor, depth: torch.Tensor, eps: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source pixel coordinates of reference pixels at depths ``depth``.

    Shapes: rays (B, 3, H*W), trans (B, 3, 1), depth (B, D, H, W) ->
    ``u, v`` (B, D, H, W) source pixel coordinates and ``z`` (B, D, H, W) source depth.
    """
    b, d, h, w = depth.shape
    pts = rays[:, :, None, :] * depth.reshape(b, 1, d, h * w) + trans[:, :, :, None]
    z = pts[:, 2]
    safe_z = torch.where(z > eps, z, torch.full_like(z, eps))
    u = pts[:, 0] / safe_z
    v = pts[:, 1] / safe_z
    return u.view(b, d, h, w), v.view(b, d, h, w), z.view(b, d, h, w)


def inside_source(u: torch.Tensor, v: torch.Tensor, z: torch.Tensor, height: int, width: int,
                  eps: float = 1e-6) -> torch.Tensor:
    """True where a projection (``project_hypotheses``) is in front of the source camera and
    inside its ``height`` x ``width`` image (pixel edges 0 to width, 0 to height)."""
    return (z > eps) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)


def warp_features(
    src_features: torch.Tensor,
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    src_from_ref: torch.Tensor,
    depth: torch.Tensor,
    offset: tuple[int, int] = (0, 0),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample source features at the projections of reference pixels at ``depth``.

    Shapes: src_features (B, C, Hs, Ws); K_* (B, 3, 3) at this level; src_from_ref (B, 4, 4);
    depth (B, D, H, W) in the reference tile whose top-left pixel is ``offset`` ->
    warped (B, C, D, H, W) and mask (B, D, H, W) (True: in front of the source camera and
    inside its image).

    Convention: pixel-centre; ``grid_sample(align_corners=False)``.
    """
    b, c, hs, ws = src_features.shape
    _, d, h, w = depth.shape
    rot, trans = relative_projection(K_ref.float(), K_src.float(), src_from_ref.float())
    rays = reference_rays(rot, h, w, offset)
    u, v, z = project_hypotheses(rays, trans, depth.float())
    mask = inside_source(u, v, z, hs, ws)
    # Samples outside the source (or behind it) read a clamped border value that the mask
    # zeroes later; u, v stay finite because z is clamped to eps above.
    grid = torch.stack([2 * u / ws - 1, 2 * v / hs - 1], dim=-1).view(b, d * h, w, 2)
    # grid_sample reads all C channels of a corner at once from NHWC input: the same values,
    # 3-5x faster on CPU than from NCHW (the output layout is unchanged).
    src_features = src_features.contiguous(memory_format=torch.channels_last)
    warped = F.grid_sample(
        src_features, grid.to(src_features.dtype), mode="bilinear",
        padding_mode="border", align_corners=False,
    )
    return warped.view(b, c, d, h, w), mask
