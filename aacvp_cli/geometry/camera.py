"""Pinhole projection helpers (numpy, and torch for the pixel grid).

The one place where world points become pixels (``world_to_pixels``): scene ranges, image
registration, the sparse check and training data all project through it.

Convention: COLMAP pixels: origin at the image corner, pixel centres at ``u + 0.5``; so
resizing an image by ``s`` is exactly ``K[:2] *= s``. torch is imported only by the functions
that make tensors, so numpy-only commands do not pay for it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


def scale_intrinsics(K: np.ndarray | torch.Tensor, sx: float, sy: float | None = None):
    """Intrinsics of the image resized by ``(sx, sy)``: rows 0 and 1 of ``K`` scaled.

    Convention: pixel-centre (COLMAP); valid for any ``(..., 3, 3)`` array or tensor.
    """
    sy = sx if sy is None else sy
    is_tensor = type(K).__module__.startswith("torch")
    out = K.clone() if is_tensor else np.array(K, dtype=np.float64, copy=True)
    out[..., 0, :] *= sx
    out[..., 1, :] *= sy
    return out


def resize_nearest(values: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width, ...) ``values`` (h, w, ...) sampled at the nearest pixel centre, the
    resize of maps that must not be interpolated (depth: no blend across edges or holes).

    Convention: pixel-centre (COLMAP): output pixel ``u`` reads ``floor((u + 0.5) * w /
    width)``, so the map stays aligned with an image resized by ``K[:2] *= s``.
    """
    h, w = values.shape[:2]
    cols = np.clip(((np.arange(width) + 0.5) * w / width).astype(np.int64), 0, w - 1)
    rows = np.clip(((np.arange(height) + 0.5) * h / height).astype(np.int64), 0, h - 1)
    return values[rows[:, None], cols[None, :]]


def pixel_grid(height: int, width: int, device=None, dtype=None) -> torch.Tensor:
    """(3, H*W) homogeneous pixel centres ``(u + 0.5, v + 0.5, 1)``, row-major (float32 unless
    ``dtype``).

    Convention: pixel-centre (COLMAP).
    """
    import torch

    dtype = torch.float32 if dtype is None else dtype
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    ones = torch.ones_like(u)
    return torch.stack([u.reshape(-1), v.reshape(-1), ones.reshape(-1)], dim=0)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) camera-frame points; returns ((N, 2) pixels, (N,) z-depth).

    Convention: pixel-centre (COLMAP).
    """
    z = points_cam[:, 2]
    uvw = points_cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / z[:, None]
    return uv, z


def world_to_pixels(points: np.ndarray, K: np.ndarray,
                    cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points to ((N, 2) pixels, (N,) z-depth) in the camera ``(K, cam_from_world)``.

    Points behind the camera keep their (meaningless) pixel and a z <= 0; z = 0 gives inf/nan
    pixels without a warning: callers select ``z > 0`` (and the image bounds) themselves.
    Convention: pixel-centre (COLMAP): the image covers ``[0, W] x [0, H]``.
    """
    return project(transform(np.asarray(points, np.float64), cam_from_world),
                   np.asarray(K, np.float64))


def unproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixels with (N,) z-depths to (N, 3) camera-frame points.

    Convention: pixel-centre (COLMAP).
    """
    homo = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)
    rays = homo @ np.linalg.inv(K).T
    return rays * depth[:, None]


def transform(points: np.ndarray, a_from_b: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (N, 3) points."""
    return points @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def turn_camera(cam_from_world: np.ndarray, rotation_vector: np.ndarray) -> np.ndarray:
    """The pose of the same camera turned about its own centre by ``rotation_vector`` (axis x
    angle in radians, in the camera's frame): a small one moves every pixel by about
    ``f * angle``, the error of an imperfect SfM or SLAM rotation.

    cam_from_world: (3, 4) or (4, 4); returns the same shape, the centre unchanged.
    """
    import cv2

    turn, _ = cv2.Rodrigues(np.asarray(rotation_vector, dtype=np.float64).reshape(3, 1))
    out = np.array(cam_from_world, dtype=np.float64, copy=True)
    # x' = T (R x + t): R' = T R, t' = T t keeps the centre -R^T t where it was.
    out[:3, :3] = turn @ out[:3, :3]
    out[:3, 3] = turn @ out[:3, 3]
    return out


def random_turn(pixels: float, focal: float, rng: np.random.Generator) -> np.ndarray:
    """(3,) random rotation vector for ``turn_camera`` whose image-centre shift has a root mean
    square of ``pixels`` at focal length ``focal`` (pixels): each axis ``N(0, s^2)``,
    ``s = pixels / (focal * sqrt 2)``, as the shift is ``focal`` times the x and y parts."""
    return rng.normal(0.0, pixels / (focal * np.sqrt(2.0)), 3)
