"""Small COLMAP projects for tests, built with ``pycolmap.synthesize_dataset``.

``make_project`` writes ``images/`` (synthesized, so sizes match the cameras) and a model in the
requested layout; ``shared_project`` returns a folder of ``../shared/data`` or skips the test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

SHARED_DATA = Path(__file__).parents[1].parent / "shared" / "data"

CAMERA_PARAMS = {
    "PINHOLE": [60.0, 60.0, 32.0, 24.0],
    "SIMPLE_PINHOLE": [60.0, 32.0, 24.0],
    "SIMPLE_RADIAL": [60.0, 32.0, 24.0, 0.05],
    "OPENCV": [60.0, 61.0, 32.0, 24.0, 0.05, -0.01, 0.001, 0.001],
}


def synthesize(num_views: int = 6, num_points: int = 200, camera_model: str = "PINHOLE",
               width: int = 64, height: int = 48, seed: int = 0) -> pycolmap.Reconstruction:
    """A reconstruction of ``num_views`` cameras looking at points in a unit cube."""
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig = 1, 1
    options.num_frames_per_rig, options.num_points3D = num_views, num_points
    options.num_points2D_without_point3D = 0
    options.camera_model_id = getattr(pycolmap.CameraModelId, camera_model)
    options.camera_width, options.camera_height = width, height
    options.camera_params = CAMERA_PARAMS[camera_model]
    return pycolmap.synthesize_dataset(options)


def write_images(rec: pycolmap.Reconstruction, image_dir: Path) -> None:
    image_dir.mkdir(parents=True, exist_ok=True)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, str(image_dir))


def make_project(root: Path, layout: str = "sparse0", text: bool = False,
                 rec: pycolmap.Reconstruction | None = None, **kwargs) -> Path:
    """Write a project; returns the path to hand to ``load_scene``.

    Layouts: ``sparse0`` (root/sparse/0), ``sparse`` (root/sparse), ``dense``
    (root/dense/{images,sparse}), ``model`` (root/sparse/0, returning the model folder itself).
    """
    rec = rec if rec is not None else synthesize(**kwargs)
    base = root / "dense" if layout == "dense" else root
    model = {"sparse0": base / "sparse" / "0", "sparse": base / "sparse",
             "dense": base / "sparse", "model": base / "sparse" / "0"}[layout]
    model.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write)(str(model))
    write_images(rec, base / "images")
    return model if layout == "model" else root


def make_split_project(root: Path, sizes: tuple[int, ...] = (2, 5), text: bool = False,
                       num_points: int = 100) -> Path:
    """A project whose ``sparse/<i>`` holds the first ``sizes[i]`` images of one synthetic
    scene (as when COLMAP's mapper splits a photo collection), with every image in
    ``images/``; returns ``root``."""
    write_images(synthesize(num_views=max(sizes), num_points=num_points), root / "images")
    for index, size in enumerate(sizes):
        rec = synthesize(num_views=max(sizes), num_points=num_points)
        for frame_id in sorted(rec.reg_frame_ids())[size:]:
            rec.deregister_frame(frame_id)
        model = root / "sparse" / str(index)
        model.mkdir(parents=True)
        (rec.write_text if text else rec.write)(str(model))
    return root


def shared_project(name: str) -> Path:
    """A project of ``../shared/data``; skips the test when the folder is absent."""
    path = SHARED_DATA / name
    if not (path / "sparse").is_dir():
        pytest.skip(f"shared data {path} is not available (real COLMAP projects live there)")
    return path


def duplicate_free_images(rec: pycolmap.Reconstruction) -> set[str]:
    """Names of images in which no point is observed twice (COLMAP counts those twice)."""
    names = set()
    for image in rec.images.values():
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        if len(ids) == len(set(ids)):
            names.add(image.name)
    return names


def look_at(center: np.ndarray, target: np.ndarray, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``center`` looking at ``target`` (y down)."""
    z = np.asarray(target, float) - np.asarray(center, float)
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ np.asarray(center, float)
    return out


def turned_project(root: Path, source: Path, pixels: float = 2.0, seed: int = 0,
                   images: list[int] | None = None) -> Path:
    """A copy of the project ``source`` (``sparse/0`` and ``images/``, linked) at ``root`` with
    every camera (or those of the image ids ``images``) turned about its centre by about
    ``pixels`` px (the points kept), as poses from a tracker are."""
    from aacvp_cli.geometry.camera import turn_camera

    rec = pycolmap.Reconstruction(str(source / "sparse" / "0"))
    rng = np.random.default_rng(seed)
    for image in rec.images.values():
        if images is not None and image.image_id not in images:
            continue
        focal = rec.cameras[image.camera_id].calibration_matrix()[0, 0]
        frame = rec.frames[image.frame_id]
        pose = turn_camera(frame.rig_from_world.matrix(), rng.normal(0, pixels / focal, 3))
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:, :3]), pose[:, 3])
    (root / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    rec.write(str(root / "sparse" / "0"))
    if not (root / "images").exists():
        (root / "images").symlink_to(source / "images", target_is_directory=True)
    return root



def jitter_keypoints(project: Path, images: list[int], pixels: float, seed: int = 0) -> None:
    """Move the keypoints of the image ids ``images`` in ``project/sparse/0`` by Gaussian
    noise of ``pixels`` px per axis, in place: errors that no pose explains (bad matches)."""
    rec = pycolmap.Reconstruction(str(project / "sparse" / "0"))
    rng = np.random.default_rng(seed)
    for image_id in images:
        for point in rec.images[image_id].points2D:
            point.xy = point.xy + rng.normal(0.0, pixels, 2)
    rec.write(str(project / "sparse" / "0"))
