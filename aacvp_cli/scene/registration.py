"""How well each image's pose agrees with the sparse model: the reprojection error of its points.

Every registered image observes sparse points (its keypoints with a 3D point). Projecting those
points with the image's pose and camera lands near the keypoints when the pose agrees with the
other images that triangulated them. An image that reprojects its own observations much worse
than the project's typical image has a pose (or calibration) that disagrees with the rest: its
depth map, lifted with that pose, lands beside the surface the other images see, and because
its neighbours often share the error (a block of images registered together) fusion cannot
reject it. templeRing's images 32-47 are such a block (1.0-1.6 px against 0.2-0.4 px).

Convention: COLMAP pixels (a keypoint's ``xy`` is in the same frame as ``K @ X``).
"""

from __future__ import annotations

import numpy as np

from aacvp_cli.geometry.camera import world_to_pixels
from aacvp_cli.scene.model import Scene

#: An image is misregistered above this many times the project's median error ...
FACTOR = 3.0
#: ... and above this many pixels (errors below it are fine whatever the median).
FLOOR_PX = 1.0


def reprojection_errors(scene: Scene) -> np.ndarray:
    """(V,) mean reprojection error in pixels of each view's observations (NaN: none).

    Reads the keypoints from ``scene.model_dir`` (the model actually used: undistorted when
    the project needed it).
    """
    from aacvp_cli.scene.colmap import observations, read_reconstruction

    rec = read_reconstruction(scene.model_dir)
    errors = np.full(len(scene.views), np.nan)
    for index, view in enumerate(scene.views):
        xy, ids = observations(rec.images[view.image_id])
        known = np.isin(ids, scene.point_ids)  # points the scene dropped are left out
        xy = xy[known]
        rows = scene.point_index(ids[known])
        if not len(rows):
            continue
        uv, z = world_to_pixels(scene.points[rows], view.K, view.cam_from_world)
        front = z > 0
        if front.any():
            errors[index] = float(np.linalg.norm(uv[front] - xy[front], axis=1).mean())
    return errors


def error_limit(errors: np.ndarray, factor: float = FACTOR, floor: float = FLOOR_PX) -> float:
    """The automatic limit: ``max(floor, factor * median error)`` (``floor`` without errors)."""
    known = errors[np.isfinite(errors)]
    return max(floor, factor * float(np.median(known))) if len(known) else floor


def misregistered(errors: np.ndarray, limit: float) -> list[int]:
    """Indices of the views whose error is above ``limit`` (NaN is never above)."""
    with np.errstate(invalid="ignore"):
        return [int(i) for i in np.flatnonzero(errors > limit)]
