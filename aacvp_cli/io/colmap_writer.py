"""Write a COLMAP sparse model in the binary format (cameras.bin, images.bin, points3D.bin).

Plain ``struct`` writing, so every file is written atomically; COLMAP and pycolmap read these
three files and create the trivial rigs and frames themselves.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np

from aacvp_cli.io.atomic import atomic_write_bytes

PINHOLE_MODEL_ID = 1


def quaternion_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a (3, 3) rotation matrix (Shepperd's method)."""
    m = rotation
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.zeros(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def cameras_bin(K: np.ndarray, size: tuple[int, int]) -> bytes:
    """One PINHOLE camera per view, ids 1..V. Convention: COLMAP pixel centres (K as is)."""
    width, height = size
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(K)))
    for index, k in enumerate(K):
        out.write(struct.pack("<iiQQ", index + 1, PINHOLE_MODEL_ID, width, height))
        out.write(struct.pack("<4d", k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
    return out.getvalue()


def images_bin(names, cam_from_world, points2d: list[list[tuple]]) -> bytes:
    """Images with ids 1..V; ``points2d[v]`` lists ``(x, y, point3D_id)`` observations."""
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(names)))
    for index, (name, pose) in enumerate(zip(names, cam_from_world, strict=True)):
        q = quaternion_wxyz(pose[:3, :3])
        out.write(struct.pack("<i7di", index + 1, *q, *pose[:3, 3], index + 1))
        out.write(name.encode("utf-8") + b"\0")
        out.write(struct.pack("<Q", len(points2d[index])))
        for x, y, point_id in points2d[index]:
            out.write(struct.pack("<ddq", x, y, point_id))
    return out.getvalue()


def points3d_bin(points, colours, errors, tracks: list[list[tuple]]) -> bytes:
    """Points with ids 1..N; ``tracks[n]`` lists ``(image_id, point2D_idx)``."""
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(points)))
    for index, (xyz, rgb, error) in enumerate(zip(points, colours, errors, strict=True)):
        out.write(struct.pack("<Q3d3Bd", index + 1, *xyz, *(int(c) for c in rgb), error))
        out.write(struct.pack("<Q", len(tracks[index])))
        for image_id, point2d_idx in tracks[index]:
            out.write(struct.pack("<ii", image_id, point2d_idx))
    return out.getvalue()


def write_sparse_model(
    out_dir: Path, names, K, cam_from_world, size, points, colours, tracks, observations
) -> Path:
    """Write ``cameras.bin``, ``images.bin``, ``points3D.bin`` under ``out_dir``.

    ``tracks[n]`` holds 0-based view indices, ``observations[n]`` the matching (len, 2) pixels.
    Convention: COLMAP pixel centres at ``u + 0.5``.
    """
    out_dir = Path(out_dir)
    points2d: list[list[tuple]] = [[] for _ in names]
    point_tracks, errors = [], []
    for point_index, (views, pixels) in enumerate(zip(tracks, observations, strict=True)):
        track, residuals = [], []
        for view, (x, y) in zip(views, pixels, strict=True):
            track.append((int(view) + 1, len(points2d[view])))
            points2d[view].append((float(x), float(y), point_index + 1))
            residuals.append(
                _reprojection(K[view], cam_from_world[view], points[point_index], x, y)
            )
        point_tracks.append(track)
        errors.append(float(np.mean(residuals)))
    atomic_write_bytes(out_dir / "cameras.bin", cameras_bin(K, size))
    atomic_write_bytes(out_dir / "images.bin", images_bin(names, cam_from_world, points2d))
    atomic_write_bytes(
        out_dir / "points3D.bin", points3d_bin(points, colours, errors, point_tracks)
    )
    return out_dir


def _reprojection(K, cam_from_world, point, x, y) -> float:
    cam = cam_from_world[:3, :3] @ point + cam_from_world[:3, 3]
    uv = (K @ cam)[:2] / cam[2]
    return float(np.hypot(uv[0] - x, uv[1] - y))
