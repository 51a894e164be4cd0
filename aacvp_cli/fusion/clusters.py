"""Fusion by clusters of images: fuse parts independently (in parallel on Ray), then merge.

The references, in fusion order (image-id order), are cut into consecutive clusters. Each
cluster fuses its own references with :func:`aacvp_cli.fusion.fuse.run_fusion` (``part=True``)
against the same neighbours as the whole run would (any image with a depth map: the overlap),
so one task's memory is the usual few views. Alone, a cluster cannot know which pixels of its
references an earlier cluster's points already took: in one process those pixels would have
been marked and never seeded, here they seed a second copy of the same surface. Each part
therefore records, per point, the pixel it was seeded from and the pixels it took in its
agreeing neighbours; the merge drops every point seeded from a pixel that a point of an
earlier reference (in fusion order) took, replaying the references in fusion order as one
process would. What a dropped point took in later images was then taken by nobody (those
*orphans* were never seeded): one repair part fuses exactly those pixels, and the replay runs
again over all parts. What a repair point takes that a part had already seeded is the
third-order difference from a single-process run (counts within 1 % in the tests). Voxel
downsampling, if asked, runs on the merged cloud.

Convention: pixels are flat indices into each view's zero-padded depth grid (stride ``W + 2``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aacvp_cli.config import FusionConfig
from aacvp_cli.errors import InputError

log = logging.getLogger(__name__)

#: Bits of a (view, pixel) key given to the pixel (padded grids up to 2**36 pixels).
PIXEL_BITS = 36


def cut_clusters(names: list[str], count: int) -> list[list[str]]:
    """``names`` (in fusion order) as ``count`` consecutive clusters of nearly equal size."""
    count = max(1, min(count, len(names)))
    size = math.ceil(len(names) / count)
    return [names[start:start + size] for start in range(0, len(names), size)]


def _flatten(parts):
    """All parts' points as one (images, pixels, part, row) table."""
    images = [i for i, _ in parts if len(i)]
    if not images:
        empty = np.zeros((0, 1), np.int64)
        return empty, empty, np.zeros(0, np.int64), np.zeros(0, np.int64)
    width = max(i.shape[1] for i in images)

    def pad(a):
        return np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=-1)

    all_images = np.concatenate([pad(i) for i, _ in parts if len(i)]).astype(np.int64)
    all_pixels = np.concatenate([pad(p) for i, p in parts if len(i)]).astype(np.int64)
    owner = np.concatenate([np.full(len(i), k) for k, (i, _) in enumerate(parts) if len(i)])
    row = np.concatenate([np.arange(len(i)) for i, _ in parts if len(i)])
    return all_images, all_pixels, owner, row


def _rank(views: np.ndarray, order: dict[int, int]) -> np.ndarray:
    """Fusion position of each view index (-1: not a reference, or an empty slot)."""
    lookup = np.full(max(max(order, default=0), int(views.max(initial=0))) + 2, -1, np.int64)
    lookup[list(order)] = list(order.values())
    return np.where(views >= 0, lookup[np.clip(views, 0, None)], -1)


def select_points(parts: list[tuple[np.ndarray, np.ndarray]], order: dict[int, int],
                  part_of: dict[int, int] | None = None
                  ) -> tuple[list[np.ndarray], dict[int, np.ndarray]]:
    """Which points of the parts a single process would have made, and what it left untaken.

    ``parts``: per part, ``(images, pixels)`` of its points, each (M, 1 + K): the reference
    view index and seed pixel first, then each agreeing neighbour and the pixel taken there
    (-1 in unused slots). ``order``: fusion position of each reference view index. References
    are replayed in fusion order: a point is kept when no kept point of an earlier reference
    took its seed; kept points take their neighbours' pixels for later references.
    Returns per part a bool (M,) keep mask, and per view the *orphans*: pixels that a dropped
    point took in a later image of its own part (``part_of``: view index -> part), so that
    part never seeded them, and that no kept point took (a single process would have seeded
    them). Without ``part_of`` there are no orphans.
    """
    images, pixels, owner, row = _flatten(parts)
    ranks = _rank(images, order)
    keep = np.zeros(len(images), bool)
    taken: dict[int, list[np.ndarray]] = {}
    lost: dict[int, list[np.ndarray]] = {}
    by_ref = np.argsort(ranks[:, 0], kind="stable")
    bounds = np.flatnonzero(np.diff(ranks[by_ref, 0])) + 1
    for group in np.split(by_ref, bounds) if len(by_ref) else []:
        view = int(images[group[0], 0])
        before = taken.get(view)
        ok = (np.ones(len(group), bool) if before is None else
              ~np.isin(pixels[group, 0], np.concatenate(before)))
        keep[group[ok]] = True
        for chosen, into in ((group[ok], taken), (group[~ok], lost)):
            later = ranks[chosen, 1:] > ranks[chosen, :1]
            slots = later & (pixels[chosen, 1:] >= 0)
            if into is lost:
                if part_of is None:
                    continue
                home = np.array([part_of.get(int(v), -1) for v in images[chosen, 1:].ravel()],
                                np.int64).reshape(slots.shape)
                slots &= home == owner[chosen, None]
            targets, where = images[chosen, 1:][slots], pixels[chosen, 1:][slots]
            for target in np.unique(targets):
                into.setdefault(int(target), []).append(where[targets == target])
    orphans = {}
    for view, arrays in lost.items():
        gone = np.unique(np.concatenate(arrays))
        if view in taken:
            gone = gone[~np.isin(gone, np.concatenate(taken[view]))]
        if len(gone):
            orphans[view] = gone
    masks = [np.zeros(len(i), bool) for i, _ in parts]
    for k in range(len(parts)):
        masks[k][row[owner == k]] = keep[owner == k]
    return masks, orphans


def _read_part(cloud: Path):
    from aacvp_cli.fusion.fuse import pixels_path
    from aacvp_cli.io.ply import read_ply

    with np.load(pixels_path(cloud)) as data:
        return read_ply(cloud), data["images"], data["pixels"]


def merge_parts(parts: list[tuple], target: Path, order: dict[int, int]
                ) -> tuple[int, tuple | None, dict]:
    """Write the points of the parts (``(cloud, images, pixels)`` as :func:`_read_part`
    returns them) that :func:`select_points` keeps into ``target`` and its ``.vis``; returns
    ``(points written, bounding box, {"dropped": n})``."""
    from aacvp_cli.fusion.cloud import BoundingBox
    from aacvp_cli.io.ply import PlyWriter
    from aacvp_cli.io.vis import VisWriter, vis_path

    keep, _ = select_points([(images, pixels) for _, images, pixels in parts], order)
    writer, vis, box = PlyWriter(target), VisWriter(vis_path(target)), BoundingBox()
    try:
        for (cloud, images, _), mask in zip(parts, keep, strict=True):
            if mask.any():
                writer.write(cloud.xyz[mask], cloud.normals[mask], cloud.colors[mask])
                vis.write(images[mask])
                box.add(cloud.xyz[mask])
    except BaseException:
        writer.abort()
        vis.abort()
        raise
    vis.close()
    dropped = int(sum((~m).sum() for m in keep))
    return writer.close(), box.as_tuple(), {"dropped": dropped}


def _remove_part(cloud: Path) -> None:
    from aacvp_cli.fusion.fuse import pixels_path
    from aacvp_cli.io.vis import vis_path

    for path in (cloud, vis_path(cloud), pixels_path(cloud)):
        path.unlink(missing_ok=True)


def fuse_by_clusters(project: Path, out_dir: Path, config: FusionConfig, clusters: int,
                     *, images: Path | None = None, device: str = "cpu",
                     cloud: Path | None = None, scene=None,
                     run_parts: Callable | None = None):
    """Fuse the run in ``clusters`` parts and merge them into ``cloud`` (default scene.ply).

    ``run_parts(tasks)`` runs the part fusions, each a ``dict`` of :func:`run_fusion`'s
    arguments, and returns their results in order (default: one after the other here; the
    Ray path passes its own). Returns a ``FusionResult`` of the merged cloud, whose
    ``clusters`` entry in ``run.json`` says how many parts and dropped duplicates.
    """
    from aacvp_cli.fusion.fuse import (
        FusionResult,
        _record,
        downsample_cloud,
        plan_fusion,
        run_fusion,
    )
    from aacvp_cli.io.vis import vis_path

    start = time.perf_counter()
    layout, target, scene, _, references, missing, left_out = plan_fusion(
        project, out_dir, config, images, None, cloud, scene)
    order = {view.index: position for position, view in enumerate(references)}
    groups = cut_clusters([v.name for v in references], clusters)
    part_config = dataclasses.replace(config, voxel=None, preview=False)
    parts = [target.with_name(f".{target.stem}.part{k:04d}.ply") for k in range(len(groups))]
    tasks = [{"project": Path(scene.model_dir), "out_dir": layout.root, "config": part_config,
              "images": Path(scene.image_dir), "refs": names, "device": device,
              "cloud": part, "part": True} for names, part in zip(groups, parts, strict=True)]
    try:
        results = list((run_parts or _run_here)(tasks, run_fusion))
        loaded = [_read_part(r.cloud) for r in results]
        part_of = {view.index: k for k, names in enumerate(groups)
                   for view in references if view.name in set(names)}
        _, orphans = select_points([(i, p) for _, i, p in loaded], order, part_of)
        if orphans:
            results.append(_repair(tasks[0], orphans, references, parts, run_fusion))
            loaded.append(_read_part(results[-1].cloud))
        raw = target if config.voxel is None else target.with_name(f".{target.name}.raw.ply")
        count, bbox, info = merge_parts(loaded, raw, order)
        if count == 0:
            raw.unlink(missing_ok=True)
            vis_path(raw).unlink(missing_ok=True)
            raise InputError("Fusion removed every pixel of every cluster; run `aacvp fuse` "
                             "without --ray to see which filter did it.")
        if config.voxel is not None:
            count, bbox, _ = downsample_cloud(raw, target, dataclasses.replace(config,
                                                                               preview=False),
                                              references[0])
    finally:
        for part in parts:
            _remove_part(part)
    result = FusionResult(target, count, bbox, [v.name for v in references], missing,
                          min(r.min_views for r in results), None, time.perf_counter() - start,
                          sum(r.input_pixels for r in results), sum(r.view_loads for r in results),
                          misregistered=left_out)
    for r in results:
        for name in ("pixels", "with_depth", "confident", "textured", "unmasked", "seeds"):
            setattr(result.stats, name, getattr(result.stats, name) + getattr(r.stats, name))
    result.stats.points = count
    _record(layout, config, result, {"parts": len(groups), **info})
    log.info("Fused %d clusters: %d points (%d duplicates of their overlap dropped).",
             len(groups), count, info["dropped"])
    return result


def _repair(task: dict, orphans: dict[int, np.ndarray], references, parts, run_fusion):
    """Fuse the orphaned pixels (seeded by no part, taken only by dropped duplicates) as one
    more part, seeding nowhere else; its masks are not written (the parts wrote them)."""
    import torch

    by_index = {view.index: view for view in references}
    allowed = {}
    for view_index, pixels in orphans.items():
        view = by_index[view_index]
        mask = torch.zeros((view.width + 2) * (view.height + 2), dtype=torch.bool)
        mask[torch.from_numpy(pixels)] = True
        allowed[view.name] = mask
    names = [v.name for v in references if v.name in allowed]
    repair = task["cloud"].with_name(task["cloud"].name.replace("part0000", "repair"))
    parts.append(repair)
    config = dataclasses.replace(task["config"], write_masks=False, filtered_depth=False)
    log.info("Fusing %d orphaned pixels of %d images again.",
             sum(len(p) for p in orphans.values()), len(names))
    return run_fusion(**{**task, "refs": names, "cloud": repair, "config": config,
                         "allowed": allowed})


def _run_here(tasks: list[dict], run_fusion) -> list:
    return [run_fusion(**task) for task in tasks]
