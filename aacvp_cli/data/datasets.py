"""Training samples: reference + sources chosen as at inference, with crops and jitter.

A cache folder holds one ``scene_XXXXXX.npz`` per synthetic scene (deterministic by seed), or
samples come from COLMAP projects with ground-truth depth. Each sample is a dict of tensors:
``images`` (V, 3, H, W) float in [0, 1], ``K`` (V, 3, 3), ``cam_from_world`` (V, 4, 4),
``depth`` (H, W) ground truth of the reference (0 = none), ``depth_min``, ``depth_max`` (),
``sparse`` () bool: ``depth`` holds sparse points only (a real project, ``sparse_projects``).

Convention: COLMAP pixel centres; a crop at ``(x0, y0)`` shifts the principal point by
``-(x0, y0)``, a resize by ``s`` scales rows 0-1 of ``K`` by ``s``.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from aacvp_cli.geometry.camera import random_turn, resize_nearest, turn_camera
from aacvp_cli.geometry.visibility import visible_count
from aacvp_cli.io.atomic import atomic_open
from aacvp_cli.scene.ranges import depth_range_from_depths, range_position
from aacvp_cli.scene.views import score_matrix, select_from_scores


def scene_path(cache: Path, seed: int, family: str = "clutter") -> Path:
    """``scene_SEED.npz`` for the clutter family (the original cache), ``object_SEED.npz`` for
    single objects: both are listed by ``list_cached``, so their counts set the mix."""
    prefix = "scene" if family == "clutter" else family
    return Path(cache) / f"{prefix}_{seed:06d}.npz"


def cache_scene(cache: Path, seed: int, num_views: int, size: tuple[int, int],
                family: str = "clutter") -> Path:
    """Generate scene ``seed`` into the cache (skipped when present), with its view scores."""
    from aacvp_cli.data.synthetic import generate_scene

    path = scene_path(cache, seed, family)
    if path.exists():
        return path
    scene = generate_scene(seed, num_views, size, family=family)
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **scene_arrays(scene))
    return path


def scene_arrays(scene) -> dict[str, np.ndarray]:
    """The arrays a cache file holds for a ``data.synthetic.SyntheticScene`` (what
    ``load_scene_arrays`` returns): its images, depths, cameras, points, flattened tracks and
    view scores."""
    centers = np.stack([-(t[:3, :3].T @ t[:3, 3]) for t in scene.cam_from_world])
    scores, shared = score_matrix(scene.points, scene.tracks, centers)
    lengths = np.array([len(t) for t in scene.tracks], np.int64)
    flat = np.concatenate(scene.tracks) if scene.tracks else np.zeros(0, np.int64)
    return {"images": scene.images, "depths": scene.depths.astype(np.float32), "K": scene.K,
            "cam_from_world": scene.cam_from_world, "points": scene.points,
            "track_lengths": lengths, "track_views": flat.astype(np.int64),
            "scores": scores, "shared": shared}


def list_cached(cache: Path) -> list[Path]:
    """Complete scene files of the cache (synthetic and converted projects), sorted."""
    return sorted(Path(cache).glob("*.npz"))


def missing_seeds(cache: Path, seeds: range, family: str = "clutter") -> list[int]:
    """The seeds of ``seeds`` whose scene of ``family`` is not in the cache yet."""
    return [seed for seed in seeds if not scene_path(cache, seed, family).exists()]


@dataclass(frozen=True)
class SampleConfig:
    """num_views: V (reference + sources); size: (W, H) of a sample; scale_jitter: max zoom;
    min_visible: keep ground truth only where that many of the sample's sources see it (and,
    with ``min_visible_from``, only at that far into the range)."""

    num_views: int = 3
    size: tuple[int, int] = (160, 128)
    scale_jitter: float = 1.25
    colour_jitter: bool = True
    source_pool: int = 4
    #: Ground truth only where at least this many of the sample's sources see the pixel
    #: (geometry/visibility.py, from every view's dense depth; 0: everywhere). Sparse depth
    #: (real projects' points) is kept as it is.
    min_visible: int = 0
    #: ``min_visible`` only for the pixels at least this far into the depth range (position in
    #: 1/depth: 0 the near end, 1 the far end; 0: every pixel).
    min_visible_from: float = 0.0
    #: Pose error of the sources, as SfM and SLAM poses have it: each sample draws a size
    #: uniform in 0 to this many pixels (root mean square shift of the image centre at the
    #: sample's resolution) and turns every source camera about its centre by a random rotation
    #: of that size (the images stay the exact ones; 0: exact poses, no random draw).
    pose_noise: float = 0.0
    #: Lighting that changes between views, as photographs taken hours apart have it (the
    #: pavilion's midday and sunset renders): every view's image is multiplied by its own
    #: smooth gain field (log gains of this standard deviation), overall gain and tint (half
    #: of it) and, half the time, a soft shadow edge (``relight``; 0: off, no random draw).
    relight: float = 0.0


def load_scene_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of one cached scene (ValueError if the file is damaged)."""
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ValueError(f"damaged cache file {path}") from exc


def reference_depth_range(arrays: dict, ref: int, sources: list[int]) -> tuple[float, float]:
    """Depth range from the sparse points the reference observes (as at inference)."""
    lengths, flat = arrays["track_lengths"], arrays["track_views"]
    point_of = np.repeat(np.arange(len(lengths)), lengths)
    for views in ([ref], sources):
        rows = np.unique(point_of[np.isin(flat, views)])
        pose = arrays["cam_from_world"][ref]
        z = arrays["points"][rows] @ pose[2, :3] + pose[2, 3]
        if (z > 0).sum() >= 10:
            return depth_range_from_depths(z)
    depth = arrays["depths"][ref]
    return depth_range_from_depths(depth[depth > 0])


def _resize_crop(image, depth, K, scale, x0, y0, size):
    """Zoom by ``scale`` then crop ``size`` at ``(x0, y0)``; depth by nearest pixel centre."""
    w, h = size
    if scale != 1.0:
        full_h, full_w = image.shape[:2]
        new_w, new_h = int(round(full_w * scale)), int(round(full_h * scale))
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        if depth is not None:
            depth = resize_nearest(depth, new_w, new_h)
        K = K.copy()
        K[0] *= new_w / full_w
        K[1] *= new_h / full_h
    K = K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    image = image[y0 : y0 + h, x0 : x0 + w]
    depth = None if depth is None else depth[y0 : y0 + h, x0 : x0 + w]
    return image, depth, K


def _camera_artefacts(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per view, at random: a slight defocus / motion blur and JPEG compression (uint8 RGB)."""
    if rng.random() < 0.25:
        image = cv2.GaussianBlur(image, (0, 0), float(rng.uniform(0.3, 1.0)))
    if rng.random() < 0.3:
        quality = int(rng.integers(50, 96))
        ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray(image),
                                   [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            image = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED)
    return image


def _colour_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    img = image.astype(np.float32) / 255.0
    img = img * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, size=3) + rng.uniform(-0.05, 0.05)
    img = np.clip(img, 0, 1) ** rng.uniform(0.8, 1.25)
    img = img + rng.normal(0, rng.uniform(0, 0.02), img.shape)
    return np.clip(img, 0, 1).astype(np.float32)


def relight(image: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """``image`` (H, W, 3) float in [0, 1] under another light: multiplied by a smooth random
    gain field (a 3 x 3 grid of log gains of standard deviation ``strength``, bicubic), an
    overall gain and a per-channel tint (``strength / 2``) and, half the time, a soft shadow
    edge across the view (up to about ``2 strength`` darker). Returns float32 in [0, 1]."""
    height, width = image.shape[:2]
    grid = rng.normal(0.0, strength, (3, 3)).astype(np.float32)
    log_gain = cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    log_gain += np.float32(rng.normal(0.0, 0.5 * strength))  # colour jitter sets exposure too
    if rng.random() < 0.5:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        rows, cols = np.mgrid[0:height, 0:width].astype(np.float32)
        offset = (cols - rng.uniform(0, width)) * np.cos(angle) + \
            (rows - rng.uniform(0, height)) * np.sin(angle)
        softness = rng.uniform(0.02, 0.2) * max(width, height)
        log_gain -= np.float32(abs(rng.normal(0.0, 2.0 * strength))) / (
            1.0 + np.exp(-offset / softness))
    tint = np.exp(rng.normal(0.0, 0.5 * strength, 3)).astype(np.float32)
    return np.clip(image * np.exp(log_gain)[..., None] * tint, 0.0, 1.0).astype(np.float32)


def _draw_rng(ref: int, sources: list[int], x0: int, y0: int, scale: float,
              *stream: int) -> np.random.Generator:
    """A generator of its own for an augmentation (pose noise; relighting: ``stream`` 1),
    seeded by this sample's draw: the caller's ``rng`` draws the same scenes, views and crops
    with and without it, so a run and its control see equal batches."""
    return np.random.default_rng([ref, *sources, x0, y0, int(scale * 1e9), *stream])


def noisy_source_poses(poses: np.ndarray, Ks: list[np.ndarray], pixels: float,
                       rng: np.random.Generator) -> np.ndarray:
    """``poses`` (V, 4, 4), reference first, with every source turned about its centre by a
    random rotation whose image-centre shift has a root mean square of ``pixels`` at the
    source's focal length in the sample's pixels (``geometry.camera.random_turn``)."""
    out = np.array(poses, copy=True)
    for view in range(1, len(out)):
        focal = 0.5 * float(Ks[view][0, 0] + Ks[view][1, 1])
        out[view] = turn_camera(out[view], random_turn(pixels, focal, rng))
    return out


def make_sample(
    arrays: dict, cfg: SampleConfig, rng: np.random.Generator, ref: int | None = None
) -> dict[str, torch.Tensor]:
    """One training sample from a scene's arrays (random reference unless given)."""
    num = len(arrays["images"])
    if ref is None:  # sparse projects list the images with enough points to supervise
        refs = arrays.get("references")
        ref = int(rng.integers(num)) if refs is None else int(refs[rng.integers(len(refs))])
    centers = np.stack([-(t[:3, :3].T @ t[:3, 3]) for t in arrays["cam_from_world"]])
    directions = arrays["cam_from_world"][:, 2, :3]
    pool = select_from_scores(
        ref,
        arrays["scores"],
        arrays["shared"],
        centers,
        directions,
        max(cfg.source_pool, cfg.num_views - 1),
    ).sources
    picks = sorted(rng.choice(len(pool), cfg.num_views - 1, replace=False))
    sources = [pool[i] for i in picks]
    dmin, dmax = reference_depth_range(arrays, ref, sources)
    h_full, w_full = arrays["images"].shape[1:3]
    scale = float(rng.uniform(1.0, cfg.scale_jitter))
    w, h = cfg.size
    max_x = max(int(round(w_full * scale)) - w, 0)
    max_y = max(int(round(h_full * scale)) - h, 0)
    x0, y0 = int(rng.integers(max_x + 1)), int(rng.integers(max_y + 1))
    images, Ks, depth = [], [], None
    for i, view in enumerate([ref] + sources):
        img, dep, k = _resize_crop(
            arrays["images"][view],
            arrays["depths"][view] if i == 0 else None,
            arrays["K"][view],
            scale,
            x0,
            y0,
            cfg.size,
        )
        if cfg.colour_jitter:  # each view its own exposure, white balance, blur and JPEG
            images.append(_colour_jitter(_camera_artefacts(img, rng), rng))
        else:
            images.append(img / 255.0)
        Ks.append(k)
        depth = dep if i == 0 else depth
    if cfg.min_visible > 0 and not bool(arrays.get("sparse_depth", False)):
        poses = arrays["cam_from_world"]
        seen = visible_count(depth, Ks[0], poses[ref], [
            (arrays["depths"][s], arrays["K"][s], poses[s]) for s in sources])
        keep = seen >= cfg.min_visible
        if cfg.min_visible_from > 0:
            keep |= range_position(depth, dmin, dmax) < cfg.min_visible_from
        depth = np.where(keep, depth, 0.0).astype(depth.dtype)
    if cfg.relight > 0:
        light_rng = _draw_rng(ref, sources, x0, y0, scale, 1)
        images = [relight(np.asarray(img, np.float32), cfg.relight, light_rng)
                  for img in images]
    poses = arrays["cam_from_world"][[ref] + sources]
    if cfg.pose_noise > 0:
        noise_rng = _draw_rng(ref, sources, x0, y0, scale)
        poses = noisy_source_poses(poses, Ks, cfg.pose_noise * float(noise_rng.random()),
                                   noise_rng)
    return {
        "images": torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float(),
        "K": torch.from_numpy(np.stack(Ks)).float(),
        "cam_from_world": torch.from_numpy(poses).float(),
        "depth": torch.from_numpy(np.ascontiguousarray(depth)).float(),
        "depth_min": torch.tensor(dmin, dtype=torch.float32),
        "depth_max": torch.tensor(dmax, dtype=torch.float32),
        "sparse": torch.tensor(bool(arrays.get("sparse_depth", False))),
    }


class CachedSceneDataset(torch.utils.data.Dataset):
    """Samples from cached synthetic scenes; item ``i`` is scene ``i % n`` with a fresh draw."""

    def __init__(
        self, paths: list[Path], cfg: SampleConfig, seed: int = 0, fixed_reference: bool = False
    ):
        self.paths, self.cfg, self.seed, self.fixed = list(paths), cfg, seed, fixed_reference
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, index])
        arrays = load_scene_arrays(self.paths[index])
        if self.fixed:  # validation: no jitter, reference 0, best sources; masks as asked
            cfg = replace(self.cfg, scale_jitter=1.0, colour_jitter=False,
                          source_pool=self.cfg.num_views - 1)
            return make_sample(arrays, cfg, rng, ref=index % len(arrays["images"]))
        return make_sample(arrays, self.cfg, rng)
