"""Depth hypotheses: uniform planes at the coarsest level, per-pixel residual planes above it.

Residual planes (the paper's Eq. 9 and its Fig. 6): ``M`` planes symmetric around the upsampled
depth, spaced by the per-pixel depth step that moves the projection of the pixel by
``pixel_interval`` pixels along the epipolar line in the source views (the mean of that step
over the sources that see the pixel in front of them).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from aacvp_cli.geometry.warping import (
    inside_source,
    project_hypotheses,
    reference_rays,
    relative_projection,
)

#: ``far_end_beyond`` never moves the far end past this multiple of the range's own.
FAR_END_CAP = 5.0


def far_end_beyond(depth_min: float, depth_max: float, planes: int, extra: float,
                   inverse: bool) -> float:
    """The far end of a coarse plane sweep moved ``extra`` plane spacings beyond ``depth_max``.

    The spacing is that of ``planes`` planes over the range, in 1/depth when ``inverse``; the
    result is at most ``FAR_END_CAP * depth_max`` (on wide ranges the inverse-depth far end is
    within a plane or two of infinity). ``extra <= 0`` returns ``depth_max``.
    """
    if extra <= 0:
        return float(depth_max)
    cap = FAR_END_CAP * depth_max
    if inverse:
        step = (1.0 / depth_min - 1.0 / depth_max) / (planes - 1)
        inv_far = 1.0 / depth_max - extra * step
        return float(cap if inv_far <= 1.0 / cap else 1.0 / inv_far)
    return float(min(depth_max + extra * (depth_max - depth_min) / (planes - 1), cap))


def coarse_planes(
    depth_min: torch.Tensor, depth_max: torch.Tensor, num: int, height: int, width: int,
    inverse: bool = False,
) -> torch.Tensor:
    """``num`` fronto-parallel planes from ``depth_min`` to ``depth_max`` (both ends included).

    Shapes: depth_min, depth_max (B,) -> (B, num, H, W). ``inverse``: uniform in 1/depth.
    """
    steps = torch.linspace(0.0, 1.0, num, device=depth_min.device, dtype=torch.float32)
    lo, hi = depth_min.float()[:, None], depth_max.float()[:, None]
    if inverse:
        planes = 1.0 / (1.0 / lo + steps[None] * (1.0 / hi - 1.0 / lo))
    else:
        planes = lo + steps[None] * (hi - lo)
    return planes[:, :, None, None].expand(-1, -1, height, width).contiguous()


def coarse_plane_motion(
    K_ref: torch.Tensor, K_src: list[torch.Tensor], src_from_ref: list[torch.Tensor],
    src_sizes: list[tuple[int, int]], planes: torch.Tensor, stride: int = 2,
) -> list[float]:
    """Per sample, the median source-pixel motion from one coarse plane to the next: how much
    the sweep aliases.

    For every ``stride``-th reference pixel of the level and every pair of neighbouring
    planes: the distance between the pixel's projections at the two depths, in the source's
    pixels of this level, averaged over the sources where both projections are in front of
    the camera and inside the source (``src_sizes`` (height, width)); the median over the
    pixel/plane pairs that at least one source sees (0.0 where none does).

    Shapes: K_* (B, 3, 3) at this level; src_from_ref S x (B, 4, 4); planes (B, D, H, W)
    (``coarse_planes``: the same depths at every pixel, only pixel (0, 0) is read) -> B floats.
    Convention: pixel-centre.
    """
    b, _, h, w = planes.shape
    depths = planes[:, :, 0, 0].float()
    total = count = 0.0
    for k_src, pose, (sh, sw) in zip(K_src, src_from_ref, src_sizes, strict=True):
        rot, trans = relative_projection(K_ref.float(), k_src.float(), pose.float())
        rays = reference_rays(rot, h, w).view(b, 3, h, w)[..., ::stride, ::stride]
        rays = rays.reshape(b, 3, -1)  # (B, 3, P)
        sweep = depths[:, :, None, None].expand(-1, -1, 1, rays.shape[-1])  # (B, D, 1, P)
        u, v, z = (t[:, :, 0] for t in project_hypotheses(rays, trans, sweep))  # (B, D, P)
        inside = inside_source(u, v, z, sh, sw)
        step = torch.hypot(u[:, 1:] - u[:, :-1], v[:, 1:] - v[:, :-1])  # (B, D-1, P)
        seen = inside[:, 1:] & inside[:, :-1] & torch.isfinite(step)
        total = total + torch.where(seen, step, torch.zeros_like(step))
        count = count + seen.float()
    if not torch.is_tensor(count):
        return [0.0] * b
    return [float((t[c > 0] / c[c > 0]).median()) if bool((c > 0).any()) else 0.0
            for t, c in zip(total, count, strict=True)]


def planes_for_motion(motion: float, planes: int, target: float, most: int) -> int:
    """Coarse planes that bring ``motion`` (pixels per plane with ``planes`` planes) to about
    ``target``: ``planes`` where it is already at or below it, else the count whose spacing
    is ``motion / target`` times finer, rounded up to a multiple of 8 and at most ``most``
    (never below ``planes``). ``target <= 0``: ``planes``.
    """
    if target <= 0 or motion <= target:
        return planes
    wanted = 1 + (planes - 1) * motion / target
    return max(planes, min(int(most), 8 * math.ceil(wanted / 8)))


def sweep_planes(
    depth_min: torch.Tensor, depth_max: torch.Tensor, planes: int, height: int, width: int,
    inverse: bool, plane_motion: float = 0.0, most: int = 192,
    K_ref: torch.Tensor | None = None, K_src: list[torch.Tensor] | None = None,
    src_from_ref: list[torch.Tensor] | None = None,
    src_sizes: list[tuple[int, int]] | None = None,
) -> torch.Tensor:
    """The coarse sweep (B, D, H, W): ``coarse_planes`` with ``planes`` planes, or with
    ``plane_motion`` above 0 the count ``planes_for_motion`` gives the sample whose sources
    move the most per plane (the cameras of the level: K_* (B, 3, 3), src_from_ref S x
    (B, 4, 4), src_sizes S x (height, width)); the same count for the whole batch.
    """
    sweep = coarse_planes(depth_min, depth_max, planes, height, width, inverse)
    if plane_motion <= 0:
        return sweep
    motion = max(coarse_plane_motion(K_ref, K_src, src_from_ref, src_sizes, sweep))
    count = planes_for_motion(motion, planes, plane_motion, most)
    if count == planes:
        return sweep
    return coarse_planes(depth_min, depth_max, count, height, width, inverse)


def upsample_depth(depth: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bilinear upsampling of (B, h, w) depth to (B, H, W).

    Convention: pixel-centre (``align_corners=False``).
    """
    return F.interpolate(depth[:, None], size=(height, width), mode="bilinear",
                         align_corners=False)[:, 0]


def epipolar_depth_step(
    depth: torch.Tensor,
    K_ref: torch.Tensor,
    K_src: list[torch.Tensor],
    src_from_ref: list[torch.Tensor],
    pixel_interval: float = 1.0,
    offset: tuple[int, int] = (0, 0),
) -> torch.Tensor:
    """Per-pixel depth change that moves the source projection by ``pixel_interval`` pixels.

    With ``p_src(d) = (a d + b) / (c d + e)`` the derivative is analytic:
    ``du/dd = (a_u e - c b_u) / (c d + e)^2``; the step is ``pixel_interval / |dp_src/dd|``,
    averaged over the sources where ``c d + e > 0``.

    Shapes: depth (B, H, W) at this level; K_* (B, 3, 3); src_from_ref S x (B, 4, 4) -> (B, H, W).
    Convention: pixel-centre, ``offset`` is the tile's top-left reference pixel.
    """
    b, h, w = depth.shape
    d = depth.reshape(b, 1, h * w).float()
    total = torch.zeros_like(d)
    count = torch.zeros_like(d)
    for k_src, pose in zip(K_src, src_from_ref, strict=True):
        rot, trans = relative_projection(K_ref.float(), k_src.float(), pose.float())
        rays = reference_rays(rot, h, w, offset)  # (B, 3, HW)
        denom = rays[:, 2:3] * d + trans[:, 2:3]
        du = (rays[:, 0:1] * trans[:, 2:3] - rays[:, 2:3] * trans[:, 0:1]) / denom.square()
        dv = (rays[:, 1:2] * trans[:, 2:3] - rays[:, 2:3] * trans[:, 1:2]) / denom.square()
        speed = torch.sqrt(du.square() + dv.square())
        valid = (denom > 1e-6) & (speed > 1e-12)
        step = pixel_interval / speed.clamp(min=1e-12)
        total = total + torch.where(valid, step, torch.zeros_like(step))
        count = count + valid.float()
    step = total / count.clamp(min=1.0)
    fallback = 0.01 * d  # no source sees the pixel: a 1% step keeps the search local
    step = torch.where(count > 0, step, fallback)
    return torch.minimum(step, 0.25 * d).view(b, h, w)


def residual_planes(
    depth_up: torch.Tensor, step: torch.Tensor, num: int, min_depth: torch.Tensor
) -> torch.Tensor:
    """``num`` planes ``depth_up + (m - (num - 1) / 2) * step``, clamped to ``>= min_depth``.

    Shapes: depth_up, step (B, H, W); min_depth (B,) -> (B, num, H, W).
    """
    offsets = torch.arange(num, device=depth_up.device, dtype=torch.float32) - (num - 1) / 2
    planes = depth_up[:, None] + offsets[None, :, None, None] * step[:, None]
    return torch.maximum(planes, min_depth.float()[:, None, None, None])
