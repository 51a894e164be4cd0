"""Depth range of a reference view from the depths of sparse points.

The range is the ``low``-``high`` percentile of the point depths, stretched by ``margin``:
``(p_low * (1 - margin), p_high * (1 + margin))``. The defaults (1 %, 99 %, 0.25) are COLMAP's
(``MVSModel::ComputeDepthRanges``), with the same index-based percentile, so the numbers agree
with ``pycolmap.MVSModel.compute_depth_ranges``. The stretch matters: the plain 1-99 % range
of the sparse depths misses part of the true surface. On ``temple_ring`` it covers the depth
extent of the object's bounding box in 0 of 47 views (stretched by 0.10: 33, by 0.25: all 47).
On 32 views of ``aacvp synth --scenes 4 --seed 11`` with exact depth, the plain range leaves
3.9 % of the true depth pixels outside (worst view 11 %), the 0.25 stretch 0.2 % (worst 1.8 %).

With fewer than ``min_points`` depths the reference falls back to the points its source views
see (those in front of the reference and inside its image), then to the whole model, and warns.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.geometry.camera import world_to_pixels
from aacvp_cli.scene.model import Scene

log = logging.getLogger(__name__)

DEFAULT_LOW_PERCENT = 1.0
DEFAULT_HIGH_PERCENT = 99.0
DEFAULT_MARGIN = 0.25
MIN_POINTS = 10


@dataclass(frozen=True)
class DepthRange:
    """A depth range and where it came from.

    Attributes:
        dmin, dmax: the range (same units as the model), 0 < dmin < dmax.
        source: ``"reference"``, ``"sources"``, ``"model"`` (fallbacks) or ``"override"``.
        num_points: how many point depths it was computed from (0 for an override).
    """

    dmin: float
    dmax: float
    source: str
    num_points: int

    def as_tuple(self) -> tuple[float, float]:
        return (self.dmin, self.dmax)


def range_position(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Where ``depth`` sits in the range ``lo``-``hi``, uniform in 1/depth as the coarse planes
    are placed: 0 at the near end, 1 at the far end (same shape; depth floored at 1e-9)."""
    return (1 / lo - 1 / np.maximum(depth, 1e-9)) / (1 / lo - 1 / hi)


def depth_range_from_depths(
    z: np.ndarray,
    low: float = DEFAULT_LOW_PERCENT,
    high: float = DEFAULT_HIGH_PERCENT,
    margin: float = DEFAULT_MARGIN,
) -> tuple[float, float]:
    """``(dmin, dmax)`` of an array of depths: robust percentiles stretched by ``margin``.

    Non-finite and non-positive depths are ignored; raises ``ValueError`` when none is left.
    Percentiles are taken as COLMAP does: the sorted value at index ``floor(n * p / 100)``.
    A degenerate range (all depths equal) is widened so that ``dmin < dmax``.
    """
    z = np.asarray(z, dtype=np.float64).ravel()
    z = np.sort(z[np.isfinite(z) & (z > 0)])
    if z.size == 0:
        raise ValueError("no positive depth to compute a range from")
    n = z.size
    lo = z[min(int(n * low / 100.0), n - 1)]
    hi = z[min(int(n * high / 100.0), n - 1)]
    dmin, dmax = lo * (1.0 - margin), hi * (1.0 + margin)
    if not dmax > dmin:
        dmin, dmax = lo * 0.5, hi * 1.5
    return float(max(dmin, np.finfo(np.float32).tiny)), float(dmax)


def point_depths(scene: Scene, ref: int, rows: np.ndarray, in_image: bool) -> np.ndarray:
    """Depths in view ``ref`` of the points ``rows`` (indices into ``scene.points``).

    Only points in front of the camera are kept; with ``in_image`` only those that project
    inside the image too.

    Convention: COLMAP pixels (the image covers ``[0, W] x [0, H]``).
    """
    view = scene.views[ref]
    uv, z = world_to_pixels(scene.points[rows], view.K, view.cam_from_world)
    keep = z > 0
    if in_image:
        u, v = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            keep &= (u >= 0) & (u <= view.width) & (v >= 0) & (v <= view.height)
    return z[keep]


def require_points(scene: Scene, override: tuple[float, float] | None = None) -> None:
    """``InputError`` (pointing at ``--depth-range``) for a model without points and no override."""
    if override is None and len(scene.points) == 0:
        raise InputError(
            "The model has no sparse points (points3D is empty), so depth ranges cannot be "
            "estimated; pass --depth-range MIN MAX."
        )


def _check_override(override: tuple[float, float]) -> DepthRange:
    dmin, dmax = float(override[0]), float(override[1])
    if not (np.isfinite(dmin) and np.isfinite(dmax) and 0 < dmin < dmax):
        raise InputError(f"--depth-range needs 0 < MIN < MAX, got {dmin:g} {dmax:g}.")
    return DepthRange(dmin, dmax, "override", 0)


def _fallback_rows(scene: Scene, ref: int, sources: Sequence[int]) -> np.ndarray:
    ids = [scene.views[i].point_ids for i in (ref, *sources)]
    return np.unique(scene.point_index(np.unique(np.concatenate(ids))))


def _depths_with_fallback(
    scene: Scene, ref: int, sources: Sequence[int], min_points: int
) -> tuple[np.ndarray, str]:
    """Depths of the reference's points, else of its sources' points, else of all points."""
    z = point_depths(scene, ref, scene.point_index(scene.views[ref].point_ids), in_image=False)
    if len(z) >= min_points:
        return z, "reference"
    z = point_depths(scene, ref, _fallback_rows(scene, ref, sources), in_image=True)
    if len(z) >= min_points:
        return z, "sources"
    return point_depths(scene, ref, np.arange(len(scene.points)), in_image=True), "model"


def estimate_depth_range(
    scene: Scene,
    ref: int,
    sources: Sequence[int] = (),
    margin: float = DEFAULT_MARGIN,
    override: tuple[float, float] | None = None,
    low: float = DEFAULT_LOW_PERCENT,
    high: float = DEFAULT_HIGH_PERCENT,
    min_points: int = MIN_POINTS,
) -> DepthRange:
    """Depth range of view ``ref`` (index into ``scene.views``) with its provenance.

    Raises ``InputError`` (pointing at ``--depth-range``) when the model has no sparse points,
    or none lies in front of the reference.
    """
    if override is not None:
        return _check_override(override)
    name = scene.views[ref].name
    require_points(scene)
    z, source = _depths_with_fallback(scene, ref, sources, min_points)
    if len(z) == 0:
        raise InputError(
            f"No sparse point lies in front of image {name}, so its depth range cannot be "
            "estimated; pass --depth-range MIN MAX."
        )
    if source != "reference":
        log.warning("Image %s observes fewer than %d sparse points; its depth range comes "
                    "from %d points %s.", name, min_points, len(z),
                    "seen by its source views" if source == "sources" else "of the whole model")
    dmin, dmax = depth_range_from_depths(z, low, high, margin)
    return DepthRange(dmin, dmax, source, len(z))


def depth_range(
    scene: Scene,
    ref: int,
    sources: Sequence[int] = (),
    margin: float = DEFAULT_MARGIN,
    override: tuple[float, float] | None = None,
) -> tuple[float, float]:
    """``(dmin, dmax)`` of view ``ref``; see :func:`estimate_depth_range`."""
    return estimate_depth_range(scene, ref, sources, margin=margin, override=override).as_tuple()
