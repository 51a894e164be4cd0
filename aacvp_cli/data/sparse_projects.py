"""Training scenes from real COLMAP projects without dense ground truth: sparse-point depth.

Every registered image observes sparse points; their depth in the image is metric ground truth
at a few hundred to a few thousand pixels (SfM triangulated them from many views). A project is
converted once into the cache format of ``datasets.cache_scene`` with ``depths`` holding, per
image, the z-depth of its reliable points at the pixel they project to and 0 elsewhere, and
``sparse_depth`` set, so training supervises only those pixels (``training.losses``'s
``sparse_depth_pyramid``). Reliable: a track of at least ``min_track`` images and a mean
reprojection error of at most ``max_error`` pixels.

``held_out`` (a fraction of the points, drawn by a seeded generator) is never written into
``depths``: those points stay for validating what was learned (``aacvp adapt``).

Convention: COLMAP pixel centres; images are scaled by ``s`` with ``K[:2] *= s`` (never
cropped), so that their short side is ``upscale`` times the sample's short side (or the full
image, if smaller); a point at ``(u, v)`` lands in pixel ``(floor(u), floor(v))``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.geometry.camera import world_to_pixels
from aacvp_cli.io.atomic import atomic_open
from aacvp_cli.io.images import read_image_rgb

#: Points seen by fewer images, or reprojecting worse (pixels), do not supervise.
MIN_TRACK = 3
MAX_ERROR_PX = 2.0
#: Points an image needs to be used as a training reference.
MIN_POINTS_PER_IMAGE = 20


def reliable_points(rec, point_ids: np.ndarray, min_track: int = MIN_TRACK,
                    max_error: float = MAX_ERROR_PX) -> np.ndarray:
    """(N,) bool: which of ``point_ids`` have a track of ``min_track`` images and a mean
    reprojection error of at most ``max_error`` pixels in ``rec`` (a pycolmap Reconstruction).
    """
    keep = np.zeros(len(point_ids), bool)
    for i, pid in enumerate(point_ids):
        point = rec.points3D[int(pid)]
        keep[i] = point.track.length() >= min_track and point.error <= max_error
    return keep


def sparse_depth_image(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                       width: int, height: int) -> np.ndarray:
    """(H, W) float32: z-depth of ``points`` (N, 3) at the pixel each projects to (0: none).

    Where several points land in one pixel the nearest is kept (it occludes the others).
    Convention: COLMAP pixel centres at ``u + 0.5``: pixel ``(floor(u), floor(v))``.
    """
    depth = np.zeros((height, width), np.float32)
    if not len(points):
        return depth
    uv, z = world_to_pixels(points, K, cam_from_world)
    front = z > 0
    uv, z = uv[front], z[front]
    cols = np.floor(uv[:, 0]).astype(np.int64)
    rows = np.floor(uv[:, 1]).astype(np.int64)
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    cols, rows, z = cols[inside], rows[inside], z[inside]
    order = np.argsort(-z)  # far first, so the nearest point of a pixel is written last
    depth[rows[order], cols[order]] = z[order]
    return depth


def held_out_split(count: int, fraction: float, seed: int = 0) -> np.ndarray:
    """(count,) bool: a seeded random ``fraction`` of the points, kept out of training."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"held-out fraction must be in [0, 1), not {fraction}")
    rng = np.random.default_rng(seed)
    return rng.random(count) < fraction


def sparse_project_arrays(project: Path, cache: Path, size: tuple[int, int],
                          upscale: float = 2.0, images: Path | None = None,
                          held_out: np.ndarray | None = None,
                          min_track: int = MIN_TRACK, max_error: float = MAX_ERROR_PX,
                          run_dir: Path | None = None, scene=None) -> dict:
    """The cache arrays of a COLMAP project with sparse-point depth (see the module).

    ``size``: (W, H) of the training samples; ``held_out``: (N,) bool over the scene's points
    (``scene.points`` order) never written into ``depths``; the reliable ones go to
    ``held_out_depths`` (V, H, W) instead, for validation. Undistorted images (non-pinhole
    cameras) go under ``run_dir`` (a run folder that has them already, so they are not made
    twice), else under ``cache/undistorted/<project name>``. ``scene``: the project already
    loaded with ``load_scene(project, images=images, out_dir=run_dir)`` (not loaded again).
    """
    from aacvp_cli.scene.colmap import load_scene, read_reconstruction
    from aacvp_cli.scene.views import scene_score_matrix

    project = Path(project)
    if run_dir is None:
        run_dir = Path(cache) / "undistorted" / project.resolve().name
    if scene is None:
        scene = load_scene(project, images=images, out_dir=run_dir)
    if len(scene.views) < 3:
        raise InputError(f"{project} has {len(scene.views)} registered images; training on a "
                         "project needs at least 3.")
    rec = read_reconstruction(scene.model_dir)
    reliable = reliable_points(rec, scene.point_ids, min_track, max_error)
    keep = reliable & ~held_out if held_out is not None else reliable
    check = reliable & held_out if held_out is not None else None
    target_short = upscale * min(size)
    out_images, out_depths, Ks, used, checks = [], [], [], [], []
    for view in scene.views:
        scale = min(1.0, target_short / min(view.width, view.height))
        new_w, new_h = int(round(view.width * scale)), int(round(view.height * scale))
        if new_w < size[0] or new_h < size[1]:  # a sample must fit inside the image
            scale = max(size[0] / view.width, size[1] / view.height)
            new_w, new_h = int(np.ceil(view.width * scale)), int(np.ceil(view.height * scale))
        rgb = read_image_rgb(view.path, (view.width, view.height))
        interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (new_w, new_h), interpolation=interpolation)
        K = view.K.copy()
        K[0] *= new_w / view.width
        K[1] *= new_h / view.height
        seen = scene.point_index(view.point_ids)
        rows = seen[keep[seen]]
        depth = sparse_depth_image(scene.points[rows], K, view.cam_from_world, new_w, new_h)
        if check is not None:
            checks.append(sparse_depth_image(scene.points[seen[check[seen]]], K,
                                             view.cam_from_world, new_w, new_h))
        out_images.append(rgb), out_depths.append(depth), Ks.append(K)
        used.append(int((depth > 0).sum()) >= MIN_POINTS_PER_IMAGE)
    if len({im.shape for im in out_images}) != 1:
        raise InputError(f"{project}: training needs images of one size.")
    if sum(used) == 0:
        raise InputError(f"{project}: no image has {MIN_POINTS_PER_IMAGE} reliable sparse points "
                         f"(tracks of {min_track}+ images within {max_error} px).")
    scores, shared = scene_score_matrix(scene)
    lengths = np.array([len(t) for t in scene.tracks], np.int64)
    flat = np.concatenate(scene.tracks) if scene.tracks else np.zeros(0, np.int64)
    extra = {} if check is None else {"held_out_depths": np.stack(checks).astype(np.float32)}
    return {
        **extra,
        "images": np.stack(out_images), "depths": np.stack(out_depths).astype(np.float32),
        "K": np.stack(Ks), "cam_from_world": np.stack([v.cam_from_world for v in scene.views]),
        "points": scene.points, "track_lengths": lengths, "track_views": flat.astype(np.int64),
        "scores": scores, "shared": shared, "sparse_depth": np.array(True),
        "names": np.array([v.name for v in scene.views]),
        "references": np.flatnonzero(used).astype(np.int64),
    }


def sparse_project_to_cache(project: Path, cache: Path, size: tuple[int, int],
                            **options) -> Path:
    """Convert ``project`` once into ``cache/project_<name>.npz`` (reused when present)."""
    path = Path(cache) / f"project_{Path(project).resolve().name}.npz"
    if path.exists():
        return path
    arrays = sparse_project_arrays(project, cache, size, **options)
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path
