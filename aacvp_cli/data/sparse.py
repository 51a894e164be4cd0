"""Sparse points as SfM would give them: surface samples seen by at least two views.

Visibility is exact: a point is seen by a view when the ray from that camera through the
point's projection hits the surface at the point's own depth.
"""

from __future__ import annotations

import numpy as np

from aacvp_cli.data.cameras import camera_centres
from aacvp_cli.geometry.camera import world_to_pixels

#: Relative depth agreement for a point to count as visible in a view.
VISIBILITY_TOLERANCE = 1e-3


def _unproject(K, cam_from_world, uv, depth) -> np.ndarray:
    """(n, 2) pixels with (n,) z-depths to (n, 3) world points.

    Convention: pixel centres at ``u + 0.5`` (COLMAP).
    """
    pixels = np.column_stack([uv, np.ones(len(uv))])
    cam = (pixels @ np.linalg.inv(K).T) * depth[:, None]
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return (cam - translation) @ rotation




def visibility(renderer, K, cam_from_world, size, points, margin: float = 1.0):
    """(V, n) bool visibility and (V, n, 2) pixel positions of world points in every view.

    Points closer than ``margin`` pixels to the image border count as not visible.
    Convention: pixel centres at ``u + 0.5`` (COLMAP).
    """
    width, height = size
    centres = camera_centres(cam_from_world)
    seen = np.zeros((len(K), len(points)), bool)
    pixels = np.zeros((len(K), len(points), 2))
    for view in range(len(K)):
        uv, z = world_to_pixels(points, K[view], cam_from_world[view])
        inside = (z > 0) & np.all(uv >= margin, axis=1)
        inside &= (uv[:, 0] < width - margin) & (uv[:, 1] < height - margin)
        directions = (points[inside] - centres[view]) / z[inside, None]
        rays = np.column_stack([np.broadcast_to(centres[view], directions.shape), directions])
        t_hit = renderer.cast(rays.astype(np.float32))["t_hit"]
        visible = np.abs(t_hit - z[inside]) <= VISIBILITY_TOLERANCE * z[inside]
        seen[view, np.flatnonzero(inside)[visible]] = True
        pixels[view] = uv
    return seen, pixels


def sample_points(rng, renderer, K, cam_from_world, depths, per_view: int):
    """Sparse points with tracks and noisy 2D observations.

    Returns ``points (N, 3)``, ``tracks`` (N int64 arrays of view indices, ascending) and
    ``observations`` (N float64 arrays (len(track), 2) of pixel positions).
    Convention: pixel centres at ``u + 0.5`` (COLMAP).
    """
    num_views, height, width = depths.shape
    candidates = []
    for view in range(num_views):
        flat = rng.choice(height * width, size=min(per_view, height * width), replace=False)
        rows, cols = np.divmod(flat, width)
        depth = depths[view, rows, cols].astype(np.float64)
        keep = depth > 0
        uv = np.column_stack([cols[keep] + 0.5, rows[keep] + 0.5])
        candidates.append(_unproject(K[view], cam_from_world[view], uv, depth[keep]))
    points = np.concatenate(candidates)
    seen, pixels = visibility(renderer, K, cam_from_world, (width, height), points)
    multi = seen.sum(0) >= 2
    points, seen, pixels = points[multi], seen[:, multi], pixels[:, multi]
    tracks, observations = [], []
    for index in range(len(points)):
        views = np.flatnonzero(seen[:, index]).astype(np.int64)
        noisy = pixels[views, index] + rng.normal(0.0, 0.3, (len(views), 2))
        tracks.append(views)
        observations.append(np.clip(noisy, 0.0, [width - 1e-3, height - 1e-3]))
    # Triangulation noise: about a third of a pixel at the first observing view's depth.
    first = np.array([track[0] for track in tracks], dtype=np.int64)
    cam = np.einsum("nij,nj->ni", cam_from_world[first, :3, :3], points)
    depth = cam[:, 2] + cam_from_world[first, 2, 3]
    sigma = 0.3 * depth / K[first, 0, 0]
    noisy_points = points + rng.normal(0.0, 1.0, points.shape) * sigma[:, None]
    return noisy_points, tracks, observations
