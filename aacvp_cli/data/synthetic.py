"""Procedural multi-view scenes with exact ground-truth depth, in memory or as COLMAP projects.

``generate_scene(seed)`` builds a room (or a far backdrop) full of random textured objects,
places cameras that look at it, ray-casts supersampled colour and exact per-pixel z-depth, and
samples sparse points the way SfM would see them. The whole scene is then scaled to metres by a
random factor, so absolute depth cannot be learned. ``write_colmap_project`` writes it as an
ordinary COLMAP project plus ``gt_depth/<name>.pfm``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.config import SYNTH_FAMILIES
from aacvp_cli.data.cameras import OBJECT_FOV_RANGE, random_intrinsics, random_rig, ring_rig
from aacvp_cli.data.gt_depth import write_gt_depths
from aacvp_cli.data.layout import REACH, build_object_world, build_world
from aacvp_cli.data.render import Renderer, expose
from aacvp_cli.data.sparse import sample_points
from aacvp_cli.io.atomic import atomic_write_bytes, atomic_write_text
from aacvp_cli.io.colmap_writer import write_sparse_model

#: Camera-to-target distance in metres is drawn log-uniformly from this range.
METRES_PER_UNIT = (0.8, 12.0)
GENERATOR_VERSION = 1
#: ``facade``: nothing closer to a camera than a share of the camera-to-target distance drawn
#: log-uniformly from this range (the clutter family: 0.15, ``layout.NEAR``).
FACADE_NEAR = (0.3, 0.65)


@dataclass
class SyntheticScene:
    """One synthetic scene. ``V`` views of ``H x W`` pixels, ``N`` sparse points.

    Convention: ``K`` uses COLMAP pixel centres (``u + 0.5``); ``cam_from_world`` maps world
    points (metres) to the camera frame (x right, y down, z forward); ``depths`` are z-depths.
    """

    names: list[str]  # image file names, "0000.png", ...
    images: np.ndarray  # (V, H, W, 3) uint8 RGB
    depths: np.ndarray  # (V, H, W) float32 z-depth, > 0 where a surface is hit, 0 = none
    K: np.ndarray  # (V, 3, 3) float64
    cam_from_world: np.ndarray  # (V, 4, 4) float64
    points: np.ndarray  # (N, 3) float64 noisy surface samples seen by >= 2 views
    tracks: list[np.ndarray]  # N int64 arrays of the view indices observing each point
    observations: list[np.ndarray] = field(default_factory=list)  # N (len(track), 2) pixels
    info: dict = field(default_factory=dict)  # seed, metres per unit, generator version


def generate_scene(
    seed: int,
    num_views: int = 8,
    size: tuple[int, int] = (160, 128),
    supersample: int = 2,
    family: str = "clutter",
) -> SyntheticScene:
    """A random scene, identical for the same arguments. ``size`` is ``(width, height)``.

    Geometry, cameras (fov, poses) and scale depend only on ``seed``, ``num_views`` and
    ``family`` (see ``config.SYNTH_FAMILIES``), so the same seed gives the same scene at any
    image size.
    Convention: COLMAP pixel centres; depth is z-depth sampled at the pixel centres.
    """
    size = (int(size[0]), int(size[1]))
    if min(size) < 8 or num_views < 2 or supersample < 1:
        raise ValueError("need width, height >= 8, num_views >= 2 and supersample >= 1")
    if family not in SYNTH_FAMILIES:
        raise ValueError(f"family must be one of {', '.join(SYNTH_FAMILIES)}, not {family!r}")
    streams = np.random.SeedSequence(seed).spawn(3)
    geometry, sensor, sparse = (np.random.default_rng(stream) for stream in streams)
    if family == "object":
        K = random_intrinsics(geometry, *size, fov_range=OBJECT_FOV_RANGE)
        tan_half = min(0.5 * size[0] / K[0, 0], 0.5 * size[1] / K[1, 1])
        cam_from_world, target = ring_rig(geometry, num_views, tan_half)
        world = build_object_world(geometry, cam_from_world, K, size, target)
    else:
        K = random_intrinsics(geometry, *size)
        cam_from_world, target = random_rig(geometry, num_views)
        placement = {}
        if family == "facade":
            near = float(np.exp(geometry.uniform(*np.log(FACADE_NEAR))))
            placement = {"near": near, "reach": (1.5 * near, REACH[1]), "outdoor_share": 0.0}
        world = build_world(geometry, cam_from_world, K, size, target, **placement)
    scale = float(np.exp(geometry.uniform(*np.log(METRES_PER_UNIT))))
    renderer = Renderer(world)
    images, depths = _render_views(renderer, K, cam_from_world, size, supersample, sensor)
    Ks = np.repeat(K[None], num_views, axis=0)
    # About as many points as SfM finds: 100 to 400 candidates per view.
    per_view = int(np.clip(size[0] * size[1] // 1000, 100, 400))
    points, tracks, observations = sample_points(
        sparse, renderer, Ks, cam_from_world, depths, per_view
    )
    cam_from_world = cam_from_world.copy()
    cam_from_world[:, :3, 3] *= scale
    return SyntheticScene(
        names=[f"{view:04d}.png" for view in range(num_views)],
        images=images,
        depths=(depths * np.float32(scale)).astype(np.float32),
        K=Ks,
        cam_from_world=cam_from_world,
        points=points * scale,
        tracks=tracks,
        observations=observations,
        info={
            "seed": int(seed),
            "metres_per_unit": scale,
            "generator": GENERATOR_VERSION,
            "family": family,
            "supersample": int(supersample),
        },
    )


def _render_views(renderer, K, cam_from_world, size, supersample, rng):
    """((V, H, W, 3) uint8 images, (V, H, W) float32 z-depths) of every camera."""
    images, depths = [], []
    for pose in cam_from_world:
        colour, depth = renderer.radiance(K, pose, size, supersample)
        images.append(expose(colour, rng))
        depths.append(renderer.depth(K, pose, size) if depth is None else depth)
    return np.stack(images), np.stack(depths)


def _point_colours(scene: SyntheticScene) -> np.ndarray:
    """(N, 3) uint8 colour of each point in the first view of its track.

    Convention: pixel ``(col, row)`` covers ``[col, col + 1) x [row, row + 1)`` (COLMAP).
    """
    colours = np.zeros((len(scene.points), 3), np.uint8)
    height, width = scene.depths.shape[1:]
    for index, (views, pixels) in enumerate(zip(scene.tracks, scene.observations, strict=True)):
        col = min(int(pixels[0, 0]), width - 1)
        row = min(int(pixels[0, 1]), height - 1)
        colours[index] = scene.images[views[0], row, col]
    return colours


def _observations(scene: SyntheticScene) -> list[np.ndarray]:
    """Stored 2D observations, or exact reprojections of the points when there are none.

    Convention: COLMAP pixel centres at ``u + 0.5``.
    """
    if scene.observations:
        return scene.observations
    out = []
    for point, views in zip(scene.points, scene.tracks, strict=True):
        cam = scene.cam_from_world[views, :3, :3] @ point + scene.cam_from_world[views, :3, 3]
        uvw = np.einsum("vij,vj->vi", scene.K[views], cam)
        out.append(uvw[:, :2] / uvw[:, 2:])
    return out


def _encode_image(name: str, image: np.ndarray, jpeg_quality: int) -> bytes:
    suffix = Path(name).suffix.lower() or ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if suffix in (".jpg", ".jpeg") else []
    ok, encoded = cv2.imencode(suffix, image[:, :, ::-1], params)
    if not ok:
        raise RuntimeError(f"could not encode {name}")
    return encoded.tobytes()


def write_colmap_project(
    scene: SyntheticScene, out_dir: Path, depth_format: str = "pfm", jpeg_quality: int = 95
) -> Path:
    """Write ``images/``, ``sparse/0/`` (binary, PINHOLE), ``gt_depth/``, then ``synth.json``.

    Image files are encoded by the suffix of ``scene.names`` (PNG, or JPEG at ``jpeg_quality``).
    Ground truth is ``gt_depth/<name>.pfm`` (``depth_format="pfm"``, exact float32) or
    ``gt_depth/<name>.png`` plus ``depth_scale.json`` (``"png16"``; see ``data.gt_depth``).
    Returns ``out_dir``. Every file is written atomically, ``synth.json`` last.
    Convention: COLMAP pixel centres; gt depth is z-depth in metres, 0 = no surface.
    """
    out_dir = Path(out_dir)
    height, width = scene.depths.shape[1:]
    for name, image in zip(scene.names, scene.images, strict=True):
        atomic_write_bytes(out_dir / "images" / name, _encode_image(name, image, jpeg_quality))
    write_gt_depths(out_dir / "gt_depth", scene.names, scene.depths, depth_format)
    observations = _observations(scene)
    write_sparse_model(
        out_dir / "sparse" / "0",
        scene.names,
        scene.K,
        scene.cam_from_world,
        (width, height),
        scene.points,
        _point_colours(replace(scene, observations=observations)),
        scene.tracks,
        observations,
    )
    suffix = "pfm" if depth_format == "pfm" else "png (x depth_scale.json)"
    info = {
        **scene.info,
        "views": len(scene.names),
        "width": int(width),
        "height": int(height),
        "points": len(scene.points),
        "gt_depth": f"gt_depth/<image name>.{suffix}, z-depth in metres, 0 = none",
    }
    atomic_write_text(out_dir / "synth.json", json.dumps(info, indent=2) + "\n")
    return out_dir


def make_project(
    seed: int,
    out_dir: Path,
    num_views: int,
    size: tuple[int, int],
    supersample: int = 2,
    image_format: str = "png",
    depth_format: str = "pfm",
    family: str = "clutter",
) -> Path:
    """Generate one scene and write it as a COLMAP project (``synth.json`` is written last).

    ``image_format`` is ``png`` or ``jpg`` (quality 95); ``depth_format`` ``pfm`` or ``png16``.
    """
    scene = generate_scene(seed, num_views=num_views, size=size, supersample=supersample,
                           family=family)
    if image_format != "png":
        scene = replace(scene, names=[f"{Path(n).stem}.{image_format}" for n in scene.names])
    return write_colmap_project(scene, out_dir, depth_format=depth_format)
