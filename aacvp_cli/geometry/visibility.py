"""Which sources see a reference pixel, from true depth maps (synthetic scenes).

A reference pixel, lifted with its true depth and projected into a source, is seen there when
it lands inside the image and the source's own true depth at that pixel is the same surface
(within ``tolerance`` relative depth): otherwise something nearer hides it, or it is out of
view. No plane sweep can find a pixel no source sees.

Convention: COLMAP pixels (centres at ``u + 0.5``); a projection ``u`` falls in pixel
``floor(u)``; depths are z-depths, 0 = unknown; poses are ``cam_from_world`` (4, 4).
"""

from __future__ import annotations

import numpy as np

from aacvp_cli.geometry.camera import transform, unproject, world_to_pixels

#: Relative depth difference below which the source's surface is the reference's point.
VISIBLE_TOLERANCE = 0.03


def _lift(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
          scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """World points (H * W, 3) of every reference pixel at ``scale`` times its depth, and
    those depths (H * W,) float64 (pixel centres at ``u + 0.5``)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    uv = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], axis=1).astype(np.float64)
    z_ref = scale * depth.ravel().astype(np.float64)
    world = transform(unproject(uv, z_ref, np.asarray(K, np.float64)),
                      np.linalg.inv(cam_from_world))
    return world, z_ref


def _seen_from(world: np.ndarray, z_ref: np.ndarray, src_depth: np.ndarray,
               src_K: np.ndarray, src_cam_from_world: np.ndarray,
               tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool: the lifted points ``world`` (N, 3) with reference depths ``z_ref`` land on the
    source's true surface; and their (N, 2) source pixels."""
    pix, z = world_to_pixels(world, src_K, src_cam_from_world)
    hs, ws = src_depth.shape
    with np.errstate(invalid="ignore"):
        inside = (z > 0) & (pix[:, 0] >= 0) & (pix[:, 1] >= 0) & (pix[:, 0] < ws) & (
            pix[:, 1] < hs)
    col = np.clip(np.floor(np.nan_to_num(pix[:, 0])), 0, ws - 1).astype(np.int64)
    row = np.clip(np.floor(np.nan_to_num(pix[:, 1])), 0, hs - 1).astype(np.int64)
    surface = src_depth[row, col].astype(np.float64)
    seen = inside & (z_ref > 0) & (surface > 0) & (np.abs(surface - z) <= tolerance * z)
    return seen, pix


def seen_by(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
            src_depth: np.ndarray, src_K: np.ndarray, src_cam_from_world: np.ndarray,
            tolerance: float = VISIBLE_TOLERANCE) -> np.ndarray:
    """(H, W) bool: the reference pixel's true surface point is visible in the source.

    Shapes: depth (H, W) of the reference, K (3, 3); src_depth (Hs, Ws), src_K (3, 3).
    Pixels without depth (0) are never seen.
    """
    world, z_ref = _lift(depth, K, cam_from_world)
    seen, _ = _seen_from(world, z_ref, src_depth, src_K, src_cam_from_world, tolerance)
    return seen.reshape(depth.shape)


def visible_count(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                  sources: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  tolerance: float = VISIBLE_TOLERANCE) -> np.ndarray:
    """(H, W) int: how many of ``sources`` (each ``(depth, K, cam_from_world)``) see each pixel."""
    world, z_ref = _lift(depth, K, cam_from_world)
    count = np.zeros(len(z_ref), dtype=np.int32)
    for src_depth, src_K, src_pose in sources:
        count += _seen_from(world, z_ref, src_depth, src_K, src_pose, tolerance)[0]
    return count.reshape(depth.shape)


def motion_per_percent(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                       sources: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                       tolerance: float = VISIBLE_TOLERANCE) -> np.ndarray:
    """(H, W) float: how far, in pixels, the reference pixel's point moves in the source that
    sees it best when its depth grows by 1 % (the largest such motion over the ``sources``
    that see it, each ``(depth, K, cam_from_world)``); 0 where no source sees it.

    A plane sweep places a pixel within 1 % only if it matches to better than this motion:
    below a quarter of a pixel, within 1 % asks for sub-quarter-pixel matching.
    """
    return count_and_motion(depth, K, cam_from_world, sources, tolerance)[1]


def count_and_motion(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                     sources: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                     tolerance: float = VISIBLE_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """``visible_count`` (H, W) int and ``motion_per_percent`` (H, W) float in one pass over
    the sources (each reference pixel lifted once, each source tested once)."""
    near, z_ref = _lift(depth, K, cam_from_world)
    far, _ = _lift(depth, K, cam_from_world, scale=1.01)
    count = np.zeros(len(z_ref), dtype=np.int32)
    best = np.zeros(len(z_ref))
    for src_depth, src_K, src_pose in sources:
        seen, a = _seen_from(near, z_ref, src_depth, src_K, src_pose, tolerance)
        b, _ = world_to_pixels(far, src_K, src_pose)
        motion = np.nan_to_num(np.linalg.norm(b - a, axis=1))
        best = np.where(seen, np.maximum(best, motion), best)
        count += seen
    return count.reshape(depth.shape), best.reshape(depth.shape)
