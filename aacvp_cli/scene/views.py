"""Source-view selection by covisibility weighted by triangulation angle (vectorised numpy).

Every sparse point seen by views ``a`` and ``b`` adds ``w(angle)`` to ``score[a, b]``, where
``angle`` is the angle at the point between the rays to the two camera centres and ``w`` is a
piecewise Gaussian: 1 at 5 degrees, sigma 1 degree below and 10 degrees above, 0 under 1 degree
(too little parallax to tell depths apart). Sources need a score of at least ``MIN_SCORE``; a
reference without enough of them is topped up with (or, with none, falls back to) the nearest
camera centres with a similar viewing direction. Depth maps top up only to
``DEPTH_MIN_SOURCES``: the cost volume averages its sources, and a view that does not
triangulate the reference's points (dino_sparse_ring's neighbours 45 degrees away) drags the
average of the good ones down (sparse check 0.830 -> 0.906 within 1 % without them).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from aacvp_cli.scene.model import Scene

log = logging.getLogger(__name__)

BEST_ANGLE_DEG = 5.0
SIGMA_BELOW_DEG = 1.0
SIGMA_ABOVE_DEG = 10.0
MIN_ANGLE_DEG = 1.0
#: A source needs at least this score (one point at the best angle) to count as covisible.
MIN_SCORE = 1.0
#: Depth maps are topped up with unscored sources only to this many (fusion and training
#: samples still fill every slot).
DEPTH_MIN_SOURCES = 2
#: Fallback candidates must look within this angle of the reference's viewing direction.
FALLBACK_MAX_DIRECTION_DEG = 60.0
#: View pairs processed per numpy chunk (bounds the memory of the vectorised scoring).
CHUNK_PAIRS = 1 << 21
#: Pairs gathered before they are summed into the (V, V) matrices (each sum touches V^2 cells).
FLUSH_PAIRS = 1 << 23


@dataclass
class SourceSelection:
    """Source views of one reference (all indices into ``Scene.views``).

    Attributes:
        ref: index of the reference view.
        sources: indices of the source views, best first.
        scores: covisibility score of each source (0 for fallback picks).
        shared: number of sparse points each source shares with the reference.
        fallback: True when some sources come from the camera-position fallback.
    """

    ref: int
    sources: list[int]
    scores: list[float]
    shared: list[int]
    fallback: bool = False


def angle_weight(angle_deg: np.ndarray) -> np.ndarray:
    """Piecewise-Gaussian weight of triangulation angles in degrees (same shape, float64)."""
    angle = np.asarray(angle_deg, dtype=np.float64)
    sigma = np.where(angle < BEST_ANGLE_DEG, SIGMA_BELOW_DEG, SIGMA_ABOVE_DEG)
    weight = np.exp(-((angle - BEST_ANGLE_DEG) ** 2) / (2.0 * sigma**2))
    return np.where(angle < MIN_ANGLE_DEG, 0.0, weight)


def _flatten_tracks(tracks: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(all members, start of each track, length of each track) as int64 arrays."""
    lengths = np.fromiter(map(len, tracks), dtype=np.int64, count=len(tracks))
    flat = np.concatenate(tracks).astype(np.int64, copy=False)
    starts = np.zeros(len(tracks), dtype=np.int64)
    np.cumsum(lengths[:-1], out=starts[1:])
    return flat, starts, lengths


def _score_group(points, centers, members, iu, ju):
    """Pair keys ``(a, b)`` with ``a < b`` and their weights for tracks of one length.

    Shapes: points (n, 3), centers (V, 3), members (n, L) view indices; iu, ju (P,).
    """
    rays = centers[members] - points[:, None, :]
    rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-300)
    cos = np.einsum("npk,npk->np", rays[:, iu], rays[:, ju])
    weight = angle_weight(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    a, b = members[:, iu], members[:, ju]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    keep = lo != hi
    return lo[keep], hi[keep], weight[keep]


def score_matrix(
    points: np.ndarray, tracks: Sequence[np.ndarray], centers: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Covisibility scores and shared-point counts of every view pair.

    Args:
        points: (N, 3) sparse points (world).
        tracks: N int arrays of the view indices (rows of ``centers``) observing each point.
        centers: (V, 3) camera centres (world).

    Returns:
        ``scores`` (V, V) float64 (sum of angle weights) and ``shared`` (V, V) int64 (points
        seen by both views), symmetric with a zero diagonal. Memory is O(V^2): 5,000 views
        need 400 MB for the two results.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    num_views = len(centers)
    size = num_views * num_views
    acc = {"scores": np.zeros(size, dtype=np.float64), "shared": np.zeros(size, dtype=np.int64)}
    keys, weights = [], []

    def flush() -> None:
        if keys:
            flat_keys, flat_weights = np.concatenate(keys), np.concatenate(weights)
            keys.clear()
            weights.clear()
            acc["shared"] += np.bincount(flat_keys, minlength=size)
            acc["scores"] += np.bincount(flat_keys, weights=flat_weights, minlength=size)

    buffered = 0
    for lo, hi, weight in _pair_weights(points, tracks, centers):
        keys.append(lo * num_views + hi)
        weights.append(weight)
        buffered += len(lo)
        if buffered >= FLUSH_PAIRS:
            flush()
            buffered = 0
    flush()
    out = []
    for name in ("scores", "shared"):
        upper = acc.pop(name).reshape(num_views, num_views)
        out.append(upper + upper.T)
        del upper
    return out[0], out[1]


def _pair_weights(points, tracks, centers):
    """Yield ``(lo, hi, weight)`` chunks of all view pairs of all tracks (``lo < hi``)."""
    if not len(tracks):
        return
    flat, starts, lengths = _flatten_tracks(tracks)
    for length in np.unique(lengths[lengths >= 2]):
        rows = np.flatnonzero(lengths == length)
        iu, ju = np.triu_indices(int(length), 1)
        step = max(1, CHUNK_PAIRS // len(iu))
        for first in range(0, len(rows), step):
            chunk = rows[first : first + step]
            members = flat[starts[chunk][:, None] + np.arange(length)]
            yield _score_group(points[chunk], centers, members, iu, ju)


def fallback_order(ref: int, centers: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Other views ordered for the fallback: similar direction first, then nearest centre.

    Shapes: centers (V, 3), directions (V, 3) unit viewing directions; returns (V - 1,).
    """
    distance = np.linalg.norm(centers - centers[ref], axis=1)
    cos = directions @ directions[ref]
    similar = cos >= np.cos(np.radians(FALLBACK_MAX_DIRECTION_DEG))
    order = np.lexsort((distance * (2.0 - cos), ~similar))
    return order[order != ref]


def _top_up_order(ref: int, scores, shared, centers, directions, any_scored: bool) -> list[int]:
    """Candidates for free source slots, best first.

    Views looking in a similar direction (nearest first), then views that share points but
    triangulate them badly (best score, then most shared); a reference without any scored view
    takes the remaining views too (similar direction first, nearest first).
    """
    cos_limit = np.cos(np.radians(FALLBACK_MAX_DIRECTION_DEG))
    similar = directions @ directions[ref] >= cos_limit
    ordered = fallback_order(ref, centers, directions)
    near = [int(i) for i in ordered if similar[i]]
    covisible = np.flatnonzero((shared[ref] > 0) & ~similar)
    covisible = covisible[covisible != ref]
    covisible = covisible[np.lexsort((covisible, -shared[ref, covisible], -scores[ref, covisible]))]
    candidates = near + [int(i) for i in covisible]
    if not any_scored:
        candidates += [int(i) for i in ordered]
    return candidates


def select_from_scores(
    ref: int,
    scores: np.ndarray,
    shared: np.ndarray,
    centers: np.ndarray,
    directions: np.ndarray,
    num_src: int = 4,
    min_score: float = MIN_SCORE,
    min_sources: int | None = None,
) -> SourceSelection:
    """Top ``num_src`` sources of one reference from precomputed score matrices.

    Views scoring at least ``min_score`` come first (best first, more shared points on ties);
    free slots, up to ``min_sources`` sources in all (None: all ``num_src``), are filled from
    :func:`_top_up_order` and flagged as ``fallback``.

    Shapes: scores, shared (V, V); centers, directions (V, 3) (unit viewing directions).
    """
    row = scores[ref]
    scored = np.flatnonzero(row >= min_score)
    scored = scored[scored != ref]
    scored = scored[np.lexsort((scored, -shared[ref, scored], -row[scored]))][:num_src]
    chosen = [int(i) for i in scored]
    fallback = False
    wanted = num_src if min_sources is None else min(num_src, min_sources)
    if len(chosen) < wanted:
        for cand in _top_up_order(ref, scores, shared, centers, directions, len(scored) > 0):
            if len(chosen) >= wanted:
                break
            if cand not in chosen:
                chosen.append(cand)
                fallback = True
    return SourceSelection(
        ref=ref,
        sources=chosen,
        scores=[float(row[i]) for i in chosen],
        shared=[int(shared[ref, i]) for i in chosen],
        fallback=fallback,
    )


def scene_score_matrix(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """:func:`score_matrix` of a scene's points, tracks and camera centres."""
    centers = np.array([v.center for v in scene.views]).reshape(-1, 3)
    return score_matrix(scene.points, scene.tracks, centers)


def select_sources(
    scene: Scene, num_src: int = 4, refs: Sequence[int] | None = None,
    min_sources: int | None = None,
) -> list[SourceSelection]:
    """Source views of every reference (or of ``refs``, indices into ``scene.views``).

    A reference that shares no scored point with any view gets the fallback sources and a
    warning; one with fewer than ``num_src`` scored neighbours is topped up from the fallback
    to ``min_sources`` sources (None: to ``num_src``; depth maps use ``DEPTH_MIN_SOURCES``).
    """
    scores, shared = scene_score_matrix(scene)
    centers = np.array([v.center for v in scene.views]).reshape(-1, 3)
    directions = np.array([v.viewing_direction for v in scene.views]).reshape(-1, 3)
    out, isolated = [], []
    for ref in range(len(scene.views)) if refs is None else refs:
        selection = select_from_scores(ref, scores, shared, centers, directions, num_src,
                                       min_sources=min_sources)
        if selection.fallback and not np.any(scores[ref] >= MIN_SCORE):
            isolated.append(scene.views[ref].name)
        elif selection.fallback:
            log.debug("Image %s: topped up its sources with nearby or weakly covisible cameras.",
                      scene.views[ref].name)
        out.append(selection)
    if isolated:
        shown = ", ".join(isolated[:5]) + (", ..." if len(isolated) > 5 else "")
        log.warning(
            "%d image%s share%s almost no well-triangulated sparse point with other images "
            "(%s); using the nearest cameras with a similar viewing direction as sources.",
            len(isolated), "" if len(isolated) == 1 else "s", "s" if len(isolated) == 1 else "",
            shown,
        )
    return out
