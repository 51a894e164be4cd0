"""Training scenes from real data: a COLMAP project with ground-truth depth maps, or a folder in
the MVSNet / DTU / BlendedMVS layout, converted once into the cache format of
``datasets.cache_scene`` so that training samples them like synthetic scenes.

Convention: COLMAP pixel centres; images are resized by ``s`` with ``K[:2] *= s`` (never
cropped here) so that they just cover the training sample size.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.geometry.camera import resize_nearest
from aacvp_cli.io.atomic import atomic_open
from aacvp_cli.io.depth_scale import read_depth_scale
from aacvp_cli.io.images import read_image_rgb
from aacvp_cli.io.pfm import read_pfm


def read_depth_file(folder: Path, name: str, units_per_metre: float | None = None) -> np.ndarray:
    """Ground-truth depth of image ``name`` from ``folder``: PFM, or 16-bit PNG with a scale.

    Looks for ``<name>.pfm``, ``<stem>.pfm``, ``<name>.png``, ``<stem>.png``. A PNG is divided
    by ``units_per_metre`` or, without it, multiplied by the ``scale`` of ``depth_scale.json``.
    """
    folder, stem = Path(folder), Path(name).with_suffix("").as_posix()
    for candidate in (f"{name}.pfm", f"{stem}.pfm"):
        if (folder / candidate).is_file():
            return read_pfm(folder / candidate)
    for candidate in (f"{name}.png", f"{stem}.png"):
        path = folder / candidate
        if not path.is_file():
            continue
        values = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if values is None or values.dtype != np.uint16:
            raise InputError(f"{path} is not a 16-bit PNG depth map.")
        if units_per_metre:
            return (values / float(units_per_metre)).astype(np.float32)
        scale = read_depth_scale(folder)
        if scale is not None:
            return (values * scale).astype(np.float32)
        raise InputError(f"{path} is a 16-bit PNG: pass --gt-scale (units per metre).")
    raise InputError(f"No ground-truth depth for {name} in {folder} (.pfm or 16-bit .png).")


def _fit(image: np.ndarray, depth: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """Resize so the image just covers ``size`` (W, H); depth by nearest pixel centre."""
    h, w = image.shape[:2]
    scale = max(size[0] / w, size[1] / h)
    new_w, new_h = max(size[0], int(round(w * scale))), max(size[1], int(round(h * scale)))
    image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
    K = np.array(K, dtype=np.float64, copy=True)
    K[0] *= new_w / w
    K[1] *= new_h / h
    return image, resize_nearest(depth, new_w, new_h), K


def _save(path: Path, arrays: dict) -> Path:
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path


def colmap_project_to_cache(project: Path, gt_dir: Path, cache: Path, size: tuple[int, int],
                            units_per_metre: float | None = None) -> Path:
    """Convert a COLMAP project + ground-truth folder into one cache scene file."""
    from aacvp_cli.scene.colmap import load_scene
    from aacvp_cli.scene.views import scene_score_matrix

    scene = load_scene(project, out_dir=Path(cache) / "undistorted" / Path(project).name)
    images, depths, Ks = [], [], []
    for view in scene.views:
        rgb = read_image_rgb(view.path, (view.width, view.height))
        depth = read_depth_file(gt_dir, view.name, units_per_metre)
        if depth.shape != (view.height, view.width):
            raise InputError(f"Ground truth of {view.name} is {depth.shape[::-1]}, "
                             f"the image {view.width}x{view.height}.")
        rgb, depth, K = _fit(rgb, np.nan_to_num(depth).clip(min=0), view.K, size)
        images.append(rgb), depths.append(depth), Ks.append(K)
    if len({im.shape for im in images}) != 1:
        raise InputError(f"{project}: training needs images of one size.")
    scores, shared = scene_score_matrix(scene)
    lengths = np.array([len(t) for t in scene.tracks], np.int64)
    flat = np.concatenate(scene.tracks) if scene.tracks else np.zeros(0, np.int64)
    return _save(Path(cache) / f"project_{Path(project).resolve().name}.npz", {
        "images": np.stack(images), "depths": np.stack(depths).astype(np.float32),
        "K": np.stack(Ks), "cam_from_world": np.stack([v.cam_from_world for v in scene.views]),
        "points": scene.points, "track_lengths": lengths, "track_views": flat.astype(np.int64),
        "scores": scores, "shared": shared,
    })


def mvsnet_scan_to_cache(folder: Path, cache: Path, size: tuple[int, int]) -> Path:
    """Convert one MVSNet-layout scan (``images/``, ``cams/*_cam.txt``, ``pair.txt``,
    ``depths/*.pfm`` or ``rendered_depth_maps/*.pfm``) into one cache scene file.

    Sources come from ``pair.txt`` scores; depth ranges from the ground truth (no sparse points).
    """
    from aacvp_cli.io.mvsnet import read_cam_txt, read_pair_txt

    folder = Path(folder)
    pairs = read_pair_txt(folder / "pair.txt")
    ids = [ref for ref, _ in pairs]
    depth_dir = next((folder / d for d in ("depths", "rendered_depth_maps", "depth")
                      if (folder / d).is_dir()), None)
    if depth_dir is None:
        raise InputError(f"{folder} has no depths/ folder of ground-truth PFMs.")
    images, depths, Ks, poses = [], [], [], []
    for i in ids:
        cam = read_cam_txt(folder / "cams" / f"{i:08d}_cam.txt")
        image_path = next(folder.glob(f"images/{i:08d}.*"), None)
        if image_path is None:
            raise InputError(f"{folder}/images has no image {i:08d}.")
        K = cam.K.copy()
        K[:2, 2] += 0.5  # MVSNet cameras put pixel centres at integers
        rgb, depth, K = _fit(read_image_rgb(image_path), read_depth_file(depth_dir, f"{i:08d}"),
                             K, size)
        images.append(rgb), depths.append(depth), Ks.append(K), poses.append(cam.cam_from_world)
    scores = np.zeros((len(ids), len(ids)))
    index = {ref: n for n, ref in enumerate(ids)}
    for ref, sources in pairs:
        for src, score in sources:
            if src in index:
                scores[index[ref], index[src]] = score
    return _save(Path(cache) / f"mvsnet_{folder.name}.npz", {
        "images": np.stack(images), "depths": np.stack(depths).astype(np.float32),
        "K": np.stack(Ks), "cam_from_world": np.stack(poses), "points": np.zeros((0, 3)),
        "track_lengths": np.zeros(0, np.int64), "track_views": np.zeros(0, np.int64),
        "scores": scores, "shared": (scores > 0).astype(np.int64),
    })
