"""Small helpers on fused clouds: fused-pixel marks, voxel downsampling, bounding boxes."""

from __future__ import annotations

import numpy as np
import torch

from aacvp_cli.io.ply import PointCloud


class FusedMarks:
    """Pixels of not-yet-processed views that are already part of a point (1 bit a pixel).

    A view's marks are created when a reference first fuses one of its pixels and dropped
    when the view itself is processed, so only views between those two moments hold memory.
    """

    def __init__(self) -> None:
        self._bits: dict[int, tuple[np.ndarray, int]] = {}

    def mark(self, index: int, pixels: torch.Tensor) -> None:
        """Mark the pixels of view ``index`` that are True in the flat bool mask ``pixels``."""
        mask = pixels.cpu().numpy()
        if index in self._bits:
            mask = mask | self._unpack(index, mask.size)
        elif not mask.any():
            return
        self._bits[index] = (np.packbits(mask), mask.size)

    def pop(self, index: int, size: int, device="cpu") -> torch.Tensor | None:
        """The (size,) bool marks of view ``index`` (None without any), forgotten afterwards."""
        if index not in self._bits:
            return None
        mask = self._unpack(index, size)
        del self._bits[index]
        return torch.from_numpy(mask).to(device)

    def _unpack(self, index: int, size: int) -> np.ndarray:
        if index not in self._bits:
            return np.zeros(size, dtype=bool)
        bits, stored = self._bits[index]
        return np.unpackbits(bits, count=stored).astype(bool)

    @property
    def nbytes(self) -> int:
        return sum(bits.nbytes for bits, _ in self._bits.values())


def voxel_groups(xyz: np.ndarray, voxel: float) -> tuple[np.ndarray, int]:
    """``(group of each point (N,), number of groups)``: the occupied voxels of side ``voxel``
    in sorted voxel order (the order of :func:`voxel_downsample`'s points)."""
    if voxel <= 0:
        raise ValueError("voxel must be positive")
    keys = np.floor(np.asarray(xyz, np.float64) / voxel).astype(np.int64)
    if len(keys) == 0:
        return np.zeros(0, np.int64), 0
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    return inverse.ravel(), len(unique)


def voxel_downsample(cloud: PointCloud, voxel: float) -> PointCloud:
    """One point per occupied voxel of side ``voxel``: mean position and colour, mean normal.

    Memory is proportional to the cloud (not to the depth maps it came from).
    """
    if voxel <= 0:
        raise ValueError("voxel must be positive")
    if len(cloud) == 0:
        return cloud
    inverse, _ = voxel_groups(cloud.xyz, voxel)
    counts = np.bincount(inverse)

    def mean(values: np.ndarray) -> np.ndarray:
        columns = [np.bincount(inverse, weights=values[:, i].astype(np.float64))
                   for i in range(values.shape[1])]
        return np.stack(columns, axis=1) / counts[:, None]

    normals = mean(cloud.normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-30), 0.0)
    colors = np.clip(np.round(mean(cloud.colors)), 0, 255).astype(np.uint8)
    return PointCloud(xyz=mean(cloud.xyz).astype(np.float32),
                      normals=normals.astype(np.float32), colors=colors)


class BoundingBox:
    """Running axis-aligned bounding box of streamed points."""

    def __init__(self) -> None:
        self.low = np.full(3, np.inf)
        self.high = np.full(3, -np.inf)

    def add(self, xyz: np.ndarray) -> None:
        if len(xyz):
            self.low = np.minimum(self.low, xyz.min(axis=0))
            self.high = np.maximum(self.high, xyz.max(axis=0))

    def as_tuple(self) -> tuple[list[float], list[float]] | None:
        if not np.all(np.isfinite(self.low)):
            return None
        return self.low.tolist(), self.high.tolist()
