"""Fuse one reference view with its neighbours: consistent pixels become averaged points.

Every reference pixel with a depth that no earlier reference has fused yet (a *seed*) is
checked against each neighbour (:func:`aacvp_cli.geometry.consistency.round_trip`); with
``max_color_diff`` set, a neighbour also has to see the point in (nearly) the same grey level:
the 3 x 3-smoothed grey of the reference pixel and of the neighbour pixel it lands in differ by
at most that many grey levels (0-255). Depth that bleeds over an object's outline is consistent
between nearby views but puts background colour on object depth, which this test sees. The
same test also vetoes: a seed that more than :data:`MAX_PHOTO_VETOES` neighbours should see
(in their image, nothing clearly nearer in their depth map) in another grey level floats in
front of what they saw, and is dropped however many others agree. A seed
agreed with by at least ``min_views`` neighbours becomes one point: the mean of its own 3D
point and the agreeing neighbours' points, coloured by the mean of their pixels, with the
reference's local-plane normal. The agreeing neighbour pixels are returned as *marks*, so they
do not seed the same surface again when their view is the reference. Seeds are processed in
chunks of :data:`CHUNK_PIXELS`, which bounds the memory of one reference.

Convention: COLMAP pixels; pixel indices are flat indices into a view's zero-padded depth grid
(:func:`aacvp_cli.geometry.consistency.pad_depth`, stride ``W + 2``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from aacvp_cli.fusion.inputs import LoadedView, unpack_sums
from aacvp_cli.fusion.normals import normals_at
from aacvp_cli.geometry.consistency import errors, lift_pixels, pair_geometry, round_trip, unpad

#: Seeds checked at once (temporaries: about 100 bytes per seed and neighbour).
CHUNK_PIXELS = 1 << 18
#: With the photometric test, a seed is dropped when more neighbours than this should see it
#: (it projects into their image and their depth has nothing clearly in front of it) but see
#: another grey level. Chosen on templeRing (with --min-texture 3 --max-color-diff 10, all 47
#: images): at most 2 vetoes kept 247,850 points at silhouette agreement 0.889, at most 4
#: 380,958 at 0.877, "no more vetoes than agreeing neighbours" 356,621 at 0.879 (a one-off
#: comparison in the spirit of benchmarks/bench_temple_cloud.py, session 5).
MAX_PHOTO_VETOES = 2
#: Seeds per chunk whose per-neighbour errors are kept for the empty-result diagnosis.
SAMPLES_PER_CHUNK = 64


@dataclass
class Thresholds:
    """The consistency test: reprojection (pixels), relative depth, agreeing neighbours, and
    (None: not tested) the largest grey-level difference of a neighbour's view of the point."""

    max_reproj: float
    max_depth_diff: float
    min_views: int
    max_color_diff: float | None = None


@dataclass
class FusedPoints:
    """The result of :func:`fuse_reference`.

    Attributes:
        xyz, normals: (M, 3) float32 world points and unit normals; colors (M, 3) uint8.
        kept: (H, W) bool, reference pixels now in the cloud (its own points or fused before).
        marks: ``(view index, bool mask)`` of neighbour pixels fused into these points, over
            the neighbour's :func:`pad_depth` grid (its border pixel 0 may be set: it is
            never a seed).
        visibility: (M, 1 + K) int32 view indices of the images that fused each point: the
            reference first, then each agreeing neighbour (-1 where one did not agree).
        pixels: (M, 1 + K) int64 padded-grid pixel of each point in those images (the seed
            in the reference, where it landed in each agreeing neighbour; -1 elsewhere):
            what fusion by clusters needs to remove the points of their overlap.
        seeds: seeds checked; max_agree: most neighbours that agreed with one seed.
        err2, rel: (S, K) squared reprojection errors and relative depth differences of a
            subsample of seeds against each neighbour (inf: no depth there).
    """

    xyz: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    kept: torch.Tensor
    marks: list[tuple[int, torch.Tensor]] = field(default_factory=list)
    visibility: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.int32))
    pixels: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.int64))
    seeds: int = 0
    max_agree: int = 0
    err2: np.ndarray | None = None
    rel: np.ndarray | None = None


def _check_chunk(ref: LoadedView, neighbours, geometries, seeds, thresholds: Thresholds):
    """``(kept seeds, camera points, colours, marks, (visibility, pixels), max agreeing, error
    sample)`` of a chunk (visibility and pixels: see :class:`FusedPoints`).

    ``seeds`` are indices into the reference's padded grid (stride ``W + 2``).
    """
    d0 = ref.padded.index_select(0, seeds)
    K_inv = np.linalg.inv(ref.view.K)
    points, uv = lift_pixels(seeds, d0, ref.view.width + 2, K_inv, border=1)
    acc = [uv[0] * d0, uv[1] * d0, d0.clone()]
    tolerance = d0 * thresholds.max_depth_diff
    count = torch.zeros(len(seeds), dtype=torch.int32, device=d0.device)
    vetoes = torch.zeros_like(count)
    trips, err2, rel = [], [], []
    rows = torch.arange(0, len(seeds), max(1, len(seeds) // SAMPLES_PER_CHUNK),
                        device=d0.device)
    grey = None if thresholds.max_color_diff is None else ref.grey.index_select(0, seeds)
    for neighbour, geometry in zip(neighbours, geometries, strict=True):
        size = (neighbour.view.width, neighbour.view.height)
        trip = round_trip(points, uv, d0, geometry, neighbour.padded, size,
                          thresholds.max_reproj, tolerance)
        if grey is not None:
            seen = neighbour.grey.index_select(0, trip.padded)
            differs = seen.sub_(grey).abs_() > thresholds.max_color_diff
            trip.consistent &= ~differs
            # The neighbour should see the point: nothing in its depth map is clearly nearer.
            clear = (trip.src_depth == 0) | (
                trip.src_depth > trip.src_z * (1 - thresholds.max_depth_diff))
            vetoes += differs & clear & trip.inside
        count += trip.consistent
        weight = trip.consistent.to(d0.dtype)
        for total, part in zip(acc, trip.uvw, strict=True):
            total.addcmul_(part, weight)
        trips.append((neighbour, trip.padded, trip.consistent))
        sample = errors(trip, d0, rows)
        err2.append(sample[0])
        rel.append(sample[1])
    kept = ((count >= thresholds.min_views) & (vetoes <= MAX_PHOTO_VETOES)).nonzero().squeeze(1)
    chosen = seeds.index_select(0, kept)
    color_sum = ref.packed.index_select(0, chosen)
    marks = []
    seen_by = [torch.full((len(kept),), ref.view.index, dtype=torch.int32, device=d0.device)]
    at = [chosen]
    for neighbour, padded, consistent in trips:
        agree = consistent.index_select(0, kept)
        seen_by.append(torch.where(agree, neighbour.view.index, -1).to(torch.int32))
        at.append(torch.where(agree, padded.index_select(0, kept), -1))
        # Disagreeing entries point at padded pixel 0, a border pixel that is never a seed:
        # marking it is harmless and saves a compaction.
        landed = torch.where(agree, padded.index_select(0, kept), 0)
        color_sum += neighbour.packed.index_select(0, landed)
        marks.append((neighbour.view.index, landed))
    total = (count.index_select(0, kept) + 1).to(d0.dtype)
    mean = [part.index_select(0, kept) / total for part in acc]
    cam_points = torch.stack([mean[0] * r[0] + mean[1] * r[1] + mean[2] * r[2]
                              for r in K_inv.tolist()], dim=1)
    colors = unpack_sums(color_sum).to(d0.dtype).div_(total[:, None]).round_().clamp_(0, 255)
    sample = (torch.stack(err2, 1), torch.stack(rel, 1)) if err2 else None
    agree_max = int(count.max()) if len(count) else 0
    visibility = torch.stack(seen_by, dim=1)
    pixels = torch.stack([a.to(torch.int64) for a in at], dim=1)
    return (chosen, cam_points, colors.to(torch.uint8), marks, (visibility, pixels), agree_max,
            sample)


def fuse_reference(
    ref: LoadedView, neighbours: list[LoadedView], fused: torch.Tensor | None,
    thresholds: Thresholds,
) -> FusedPoints:
    """Fuse the seeds of ``ref`` (pixels with a depth, not in ``fused``) with ``neighbours``.

    Shapes: ``fused`` None or bool over the reference's padded grid ((H + 2) * (W + 2),).
    Convention: COLMAP pixels.
    """
    view = ref.view
    seed_mask = ref.padded > 0 if fused is None else (ref.padded > 0) & ~fused
    seeds = seed_mask.nonzero().squeeze(1)
    geometries = [pair_geometry(view.K, view.cam_from_world, n.view.K, n.view.cam_from_world)
                  for n in neighbours]
    kept = torch.zeros_like(seed_mask) if fused is None else fused.clone()
    parts, max_agree, samples = [], 0, []
    marks = {n.view.index: torch.zeros_like(n.padded, dtype=torch.bool) for n in neighbours}
    for start in range(0, len(seeds), CHUNK_PIXELS):
        chosen, cam_points, colors, chunk_marks, seen_by, agree, sample = _check_chunk(
            ref, neighbours, geometries, seeds[start : start + CHUNK_PIXELS], thresholds)
        kept[chosen] = True
        parts.append((chosen, cam_points, colors, *seen_by))
        max_agree = max(max_agree, agree)
        for index, pixels in chunk_marks:
            marks[index][pixels] = True
        if sample is not None:
            samples.append(sample)
    return _finish(ref, parts, kept, marks, len(seeds), max_agree, samples)


def _finish(ref, parts, kept, marks, seeds, max_agree, samples) -> FusedPoints:
    """World coordinates and normals of the kept seeds, as numpy arrays."""
    view = ref.view
    device = ref.depth.device
    index = torch.cat([p[0] for p in parts]) if parts else torch.zeros(0, dtype=torch.long)
    cam = torch.cat([p[1] for p in parts]).cpu().numpy() if parts else np.zeros((0, 3))
    colors = torch.cat([p[2] for p in parts]).cpu().numpy() if parts else np.zeros((0, 3))
    visibility = (torch.cat([p[3] for p in parts]).cpu().numpy() if parts
                  else np.zeros((0, 1 + len(marks)), np.int32))
    pixels = (torch.cat([p[4] for p in parts]).cpu().numpy() if parts
              else np.zeros((0, 1 + len(marks)), np.int64))
    rot, trans = view.cam_from_world[:3, :3], view.cam_from_world[:3, 3]
    xyz = ((cam.astype(np.float64) - trans) @ rot).astype(np.float32)
    normals = np.zeros((len(index), 3), np.float32)
    if len(index):
        cam_normals = normals_at(ref.padded, view.K, view.width, index.to(device))
        normals = (cam_normals.cpu().numpy().astype(np.float64) @ rot).astype(np.float32)
    err2 = rel = None
    if samples:
        err2 = torch.cat([s[0] for s in samples]).cpu().numpy()
        rel = torch.cat([s[1] for s in samples]).cpu().numpy()
    return FusedPoints(
        xyz=xyz, normals=normals, colors=colors.astype(np.uint8),
        kept=unpad(kept, view.width, view.height),
        marks=list(marks.items()), visibility=visibility, pixels=pixels,
        seeds=seeds, max_agree=max_agree, err2=err2, rel=rel,
    )
