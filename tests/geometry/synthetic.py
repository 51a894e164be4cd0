"""Analytic two-view scenes for warping tests: a textured plane seen by two pinhole cameras.

Convention: COLMAP pixels (pixel ``(x, y)`` has centre ``(x + 0.5, y + 0.5)``); the reference
camera is the world frame; ``src_from_ref`` maps reference-camera points to the source camera.
"""

from __future__ import annotations

import numpy as np
import torch


def intrinsics(f: float, width: int, height: int) -> np.ndarray:
    """(3, 3) pinhole K with the principal point at the image centre."""
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """(3, 3) rotation ``Rz @ Ry @ Rx`` from angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def rigid(rot: np.ndarray, trans) -> np.ndarray:
    """(4, 4) transform from a rotation and a translation."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, trans
    return out


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth band-limited texture on plane coordinates (metres), values in about [-1, 1]."""
    return (
        0.5 * np.sin(9.0 * x + 1.0) * np.cos(7.0 * y)
        + 0.3 * np.sin(5.0 * x - 11.0 * y + 0.3)
        + 0.2 * np.cos(13.0 * x + 4.0 * y)
    )


def render_plane(
    K: np.ndarray, cam_from_ref: np.ndarray, normal: np.ndarray, dist: float,
    height: int, width: int, pattern=texture,
) -> np.ndarray:
    """(H, W) image of the textured plane ``normal . X = dist`` (reference frame).

    The texture (``pattern(x, y)``, default ``texture``) is a function of the reference-frame
    ``(X, Y)`` of the plane point, so every camera sees the same surface pattern. Pixels whose
    ray misses the plane are NaN.
    """
    ref_from_cam = np.linalg.inv(cam_from_ref)
    ys, xs = np.mgrid[0:height, 0:width] + 0.5
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    rays = ref_from_cam[:3, :3] @ (np.linalg.inv(K) @ pix)  # directions in the reference frame
    origin = ref_from_cam[:3, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (dist - normal @ origin) / (normal @ rays)
    points = origin + lam * rays
    image = pattern(points[0], points[1])
    image[~(lam > 0)] = np.nan
    return image.reshape(height, width)


def plane_depth(K: np.ndarray, normal: np.ndarray, dist: float, height: int, width: int):
    """(H, W) reference z-depth of the plane ``normal . X = dist`` at every pixel centre."""
    ys, xs = np.mgrid[0:height, 0:width] + 0.5
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    rays = np.linalg.inv(K) @ pix  # z component 1: lam is the z-depth
    return (dist / (normal @ rays)).reshape(height, width)


def batch(array: np.ndarray) -> torch.Tensor:
    """float32 tensor with a leading batch axis."""
    return torch.as_tensor(np.asarray(array), dtype=torch.float32)[None]
