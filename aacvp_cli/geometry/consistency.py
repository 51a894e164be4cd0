"""Geometric consistency of depth maps: the round trip reference -> neighbour -> reference.

A reference pixel at depth ``d`` is lifted to 3D, projected into the neighbour, the neighbour's
depth is read at the pixel it lands in, and that neighbour point is projected back into the
reference. The neighbour agrees when the round trip lands within ``max_reproj`` pixels of the
start and its depth differs by less than ``max_depth_diff * d``.

Convention: COLMAP pixels; a projection ``u`` falls in pixel ``floor(u)``, whose centre
``floor(u) + 0.5`` is what the neighbour's depth belongs to. Neighbour depth maps are looked
up in a zero-padded grid (:func:`pad_depth`, flat index ``(row + 1) * (W + 2) + col + 1``), so
every projection outside the image reads "no depth" without a bounds mask; 0 means no depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: Depths at or below this are behind (or on) a camera.
MIN_Z = 1e-8


@dataclass
class PairGeometry:
    """Reference -> neighbour -> reference maps of one view pair, as Python floats.

    ``to_src`` (3 rows of 4) maps a reference-camera point ``X`` to ``(u z, v z, z)`` of the
    neighbour; ``to_ref`` (3 rows of 4) maps ``(u d, v d, d)`` of a neighbour pixel centre at
    depth ``d`` to ``(u z, v z, z)`` of the reference (``z`` is the reference z-depth, since
    ``K``'s last row is ``0 0 1``). Each row is ``(a, b, c, offset)``.
    """

    to_src: list[list[float]]
    to_ref: list[list[float]]


def pair_geometry(
    K_ref: np.ndarray, ref_from_world: np.ndarray, K_src: np.ndarray,
    src_from_world: np.ndarray,
) -> PairGeometry:
    """The :class:`PairGeometry` of two pinhole views (composed in float64)."""
    src_from_ref = src_from_world @ np.linalg.inv(ref_from_world)
    ref_from_src = np.linalg.inv(src_from_ref)
    to_src = np.concatenate([K_src @ src_from_ref[:3, :3], (K_src @ src_from_ref[:3, 3])[:, None]],
                            axis=1)
    to_ref = np.concatenate([K_ref @ ref_from_src[:3, :3] @ np.linalg.inv(K_src),
                             (K_ref @ ref_from_src[:3, 3])[:, None]], axis=1)
    return PairGeometry(to_src.tolist(), to_ref.tolist())


def _affine(row: list[float], x: torch.Tensor, y: torch.Tensor, z: torch.Tensor):
    """``row[0] x + row[1] y + row[2] z + row[3]`` (a new tensor)."""
    return (x * row[0]).add_(y, alpha=row[1]).add_(z, alpha=row[2]).add_(row[3])


@dataclass
class RoundTrip:
    """Result of :func:`round_trip` for N reference pixels (all (N,) tensors).

    Attributes:
        padded: int64 index of the neighbour pixel each one lands in, in the neighbour's
            zero-padded grid (:func:`pad_depth`).
        consistent: bool, the neighbour agrees.
        uvw: ``(u z, v z, z)`` in the reference of the neighbour's point, three tensors;
            finite everywhere (meaningless where the neighbour has no depth).
        src_depth: the neighbour depth that was read (0: none).
        err2h: squared reprojection error times ``z ** 2``; see :func:`errors`.
        src_z: the z-depth of the reference point in the neighbour (clamped at ``MIN_Z``).
        inside: bool, the point is in front of the neighbour and projects into its image.
    """

    padded: torch.Tensor
    consistent: torch.Tensor
    uvw: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    src_depth: torch.Tensor
    err2h: torch.Tensor
    src_z: torch.Tensor
    inside: torch.Tensor


def pad_depth(depth: torch.Tensor) -> torch.Tensor:
    """((H + 2) * (W + 2),) the depth map with a one-pixel border of zeros, flattened."""
    return torch.nn.functional.pad(depth, (1, 1, 1, 1)).reshape(-1)


def unpad(padded: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """(H, W) interior of a flattened ``(H + 2) * (W + 2)`` padded grid."""
    return padded.reshape(height + 2, width + 2)[1:-1, 1:-1]


def round_trip(
    points: tuple[torch.Tensor, ...], uv: tuple[torch.Tensor, torch.Tensor],
    depth: torch.Tensor, geometry: PairGeometry, src_padded: torch.Tensor,
    src_size: tuple[int, int], max_reproj: float, depth_tolerance: torch.Tensor,
) -> RoundTrip:
    """Check N reference pixels against one neighbour depth map.

    Args:
        points: ``(x, y, z)`` reference-camera coordinates, (N,) each.
        uv: the pixel coordinates (centres) of those pixels, (N,) each.
        depth: (N,) their z-depth (> 0).
        geometry: the pair's :class:`PairGeometry`.
        src_padded: the neighbour's depth from :func:`pad_depth`; src_size its ``(W, H)``.
        max_reproj: largest reprojection error in pixels.
        depth_tolerance: (N,) largest ``|z_back - depth|``, i.e. ``max_depth_diff * depth``
            with ``max_depth_diff < 1`` (which also rejects round trips ending behind the
            reference camera).

    Projections outside the neighbour, or behind it (where the depth is clamped to a tiny
    positive value), read the zero border and never agree. Elementwise torch only (planar
    components; a (N, 3) x (3, 3) matmul is much slower on the CPU).
    Convention: COLMAP pixels (see the module docstring).
    """
    width, height = src_size
    x, y, z = points
    src_z = _affine(geometry.to_src[2], x, y, z).clamp_min_(MIN_Z)
    col = _affine(geometry.to_src[0], x, y, z).div_(src_z).floor_().clamp_(-1, width)
    row = _affine(geometry.to_src[1], x, y, z).div_(src_z).floor_().clamp_(-1, height)
    padded = (row * (width + 2)).add_(col).add_(width + 3).long()
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height) & (src_z > MIN_Z)
    src_d = src_padded.index_select(0, padded)
    col.add_(0.5).mul_(src_d)
    row.add_(0.5).mul_(src_d)
    back = tuple(_affine(geometry.to_ref[i], col, row, src_d) for i in range(3))
    err2h = torch.mul(uv[0], back[2]).sub_(back[0]).square_()
    err2h.add_(torch.mul(uv[1], back[2]).sub_(back[1]).square_())
    consistent = err2h < back[2].square().mul_(max_reproj * max_reproj)
    consistent &= (back[2] - depth).abs_() < depth_tolerance
    consistent &= src_d > 0
    return RoundTrip(padded=padded, consistent=consistent, uvw=back, src_depth=src_d,
                     err2h=err2h, src_z=src_z, inside=inside)


def errors(trip: RoundTrip, depth: torch.Tensor, rows: torch.Tensor):
    """(squared reprojection error, relative depth difference) of ``rows``; inf: no depth."""
    z = trip.uvw[2][rows]
    valid = (trip.src_depth[rows] > 0) & (z > MIN_Z)
    safe = torch.where(valid, z, torch.ones_like(z))
    inf = torch.full_like(z, float("inf"))
    err2 = torch.where(valid, trip.err2h[rows] / (safe * safe), inf)
    rel = torch.where(valid, (z - depth[rows]).abs() / depth[rows], inf)
    return err2, rel


def lift_pixels(index: torch.Tensor, depth: torch.Tensor, stride: int, K_inv: np.ndarray,
                border: int = 0):
    """Reference-camera points and pixel centres of flat pixel indices at their depths.

    ``index`` is ``row * stride + col`` in a grid with ``border`` extra pixels on each side
    (``stride = W + 2 * border``; :func:`pad_depth` grids have ``border=1``).
    Shapes: index (N,) int64, depth (N,), K_inv (3, 3) -> ``(x, y, z)`` and ``(u, v)``, (N,)
    tensors each. Convention: COLMAP pixel centres ``(col + 0.5, row + 0.5)``.
    """
    exact = index.to(torch.float64)  # exact for any image size; faster than int64 division
    row = torch.floor(exact / stride)
    u = exact.sub_(row * stride).to(depth.dtype).add_(0.5 - border)
    v = row.to(depth.dtype).add_(0.5 - border)
    ud, vd = u * depth, v * depth
    rows = np.asarray(K_inv, dtype=np.float64).tolist()
    points = tuple(_affine(rows[i][:3] + [0.0], ud, vd, depth) for i in range(3))
    return points, (u, v)
