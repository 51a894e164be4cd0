"""Point visibility files: COLMAP's ``fused.ply.vis`` layout, next to a cloud.

For each point of ``scene.ply``, in the same order, ``scene.ply.vis`` lists the images that
fused it, so that meshers that need lines of sight (``colmap delaunay_mesher``, OpenMVS
``ReconstructMesh`` through its COLMAP importer) take our cloud. Binary, little-endian::

    uint64  number of points
    per point:  uint32 number of images, then that many uint32 image indices

An image index is the image's position among the project's registered images in image-id
order, which is COLMAP's ``image_idx`` for a dense workspace holding those images in that
order (``aacvp export colmap`` rewrites the indices for the images it exports).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from aacvp_cli.io.atomic import AtomicStream


def vis_path(cloud: str | os.PathLike) -> Path:
    """``scene.ply`` -> ``scene.ply.vis`` (COLMAP's name for a cloud's visibility file)."""
    cloud = Path(cloud)
    return cloud.with_name(cloud.name + ".vis")


def _rows(visibility: np.ndarray) -> bytes:
    """Encode (M, K) int image indices, -1 for none, as M variable-length records."""
    visibility = np.asarray(visibility)
    if visibility.ndim != 2:
        raise ValueError("visibility must be (points, slots) with -1 for empty slots")
    valid = visibility >= 0
    counts = valid.sum(axis=1).astype(np.uint32)
    # One record is [count, indices...]: put the count in front of each row, drop empties.
    table = np.concatenate([counts[:, None], np.where(valid, visibility, 0)], axis=1)
    keep = np.concatenate([np.ones((len(table), 1), bool), valid], axis=1)
    return table.astype("<u4")[keep].tobytes()


class VisWriter(AtomicStream):
    """Stream visibility records into a ``.vis`` file; atomic like :class:`PlyWriter`.

    ``write`` takes (M, K) int image indices with -1 in unused slots, in point order.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        super().__init__(path)
        self._handle.write(struct.pack("<Q", 0))

    def write(self, visibility: np.ndarray) -> None:
        self._check_open()
        self._handle.write(_rows(visibility))
        self.count += len(visibility)

    def close(self) -> int:
        """Patch the point count, move the file into place; returns the number of points."""
        return self._finish([(0, struct.pack("<Q", self.count))])


def write_vis(path: str | os.PathLike, visibility: list[np.ndarray] | np.ndarray) -> None:
    """Write a whole visibility file: a list of index arrays, or (M, K) with -1 padding."""
    if isinstance(visibility, list):
        visibility = pad_rows(visibility)
    writer = VisWriter(path)
    try:
        writer.write(visibility)
    except BaseException:
        writer.abort()
        raise
    writer.close()


def read_vis(path: str | os.PathLike) -> list[np.ndarray]:
    """The image indices of every point (a list of uint32 arrays); ValueError if damaged."""
    data = Path(path).read_bytes()
    if len(data) < 8:
        raise ValueError(f"{path} is not a visibility file (too short)")
    (count,) = struct.unpack_from("<Q", data, 0)
    words = np.frombuffer(data, dtype="<u4", offset=8)
    rows, at = [], 0
    for _ in range(count):
        if at >= len(words):
            raise ValueError(f"{path} ends before its {count} points")
        size = int(words[at])
        if at + 1 + size > len(words):
            raise ValueError(f"{path} ends inside the record of point {len(rows)}")
        rows.append(words[at + 1 : at + 1 + size].astype(np.int64))
        at += 1 + size
    if at != len(words):
        raise ValueError(f"{path} has {len(words) - at} words after its {count} points")
    return rows


def pad_rows(rows: list[np.ndarray]) -> np.ndarray:
    """A list of index arrays as (M, K) int64 with -1 padding (K = the longest row)."""
    width = max((len(r) for r in rows), default=0)
    out = np.full((len(rows), width), -1, np.int64)
    for index, row in enumerate(rows):
        out[index, : len(row)] = row
    return out


def merge_visibility(groups: np.ndarray, visibility: np.ndarray, count: int) -> np.ndarray:
    """Union the visibility of points merged into ``count`` groups (voxel downsampling).

    ``groups`` (M,) group of each point; ``visibility`` (M, K) with -1 padding. Returns
    (count, K') with -1 padding, each row's indices ascending and unique.
    """
    slots = np.repeat(groups, visibility.shape[1])
    images = visibility.reshape(-1)
    valid = images >= 0
    pairs = np.unique(np.stack([slots[valid], images[valid]], axis=1), axis=0)
    sizes = np.bincount(pairs[:, 0], minlength=count)
    out = np.full((count, int(sizes.max(initial=0))), -1, np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    out[pairs[:, 0], np.arange(len(pairs)) - starts[pairs[:, 0]]] = pairs[:, 1]
    return out
