"""``aacvp eval sparse``: each depth map against the sparse points its own image observes.

The label-free check: SfM triangulated these points from many views, so a depth map that
disagrees with them is suspect. For every 2D observation of a 3D point in an image (a point
seen twice in one image counts twice, as in COLMAP's track), the point is projected with the
``K`` of the depth map's grid (``views.json`` ``processed``, else the full-size ``K`` scaled to
the map's size) and the map is read at the nearest pixel centre. Shares within 1 / 2 / 5 %
relative depth are over *all* observations (no depth there counts as a miss; ``coverage`` says
how many had one); the median relative error is over those with a depth. For scale, the
``baseline`` share is what a map of one constant depth (the median depth of the image's own
points) would score within 1 %: on a compact object it is far from 0. An image is flagged
when it has no depth map or its within-1 % share is more than ``flag_drop`` below the median of
the images.

Convention: COLMAP pixels (pixel centres at ``u + 0.5``; nearest centre = ``floor``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.evaluation.depth import check_confidence_folder, confident_prediction
from aacvp_cli.evaluation.maps import collect_maps, processed_camera, scaled_K
from aacvp_cli.geometry.camera import world_to_pixels
from aacvp_cli.io.layout import OutputLayout

LEVELS = (0.01, 0.02, 0.05)
FLAG_DROP = 0.2
#: Images with fewer observations are reported but not judged.
MIN_OBSERVATIONS = 10


@dataclass
class SparseImage:
    """One image: counts over its observations; ``rel`` holds the measured relative errors."""

    name: str
    observations: int
    measured: int = 0
    within: list[int] = field(default_factory=lambda: [0] * len(LEVELS))
    baseline: int = 0
    rel: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    status: str = "ok"
    flagged: bool = False

    def shares(self) -> list[float]:
        return [c / self.observations if self.observations else math.nan for c in self.within]

    def to_dict(self, levels=LEVELS) -> dict:
        out = {"name": self.name, "status": self.status, "flagged": self.flagged,
               "observations": self.observations, "measured": self.measured,
               "coverage": self.measured / self.observations if self.observations else math.nan}
        for level, share in zip(levels, self.shares(), strict=True):
            out[f"within_{level * 100:g}pct"] = share
        out["baseline_within_1pct"] = (self.baseline / self.observations if self.observations
                                       else math.nan)
        out["median_rel"] = float(np.median(self.rel)) if self.rel.size else math.nan
        return out


@dataclass
class SparseReport:
    """Per-image rows, the pooled row ("overall") and the median within-1 % of the images."""

    images: list[SparseImage]
    overall: SparseImage
    median_within_1pct: float
    flag_drop: float = FLAG_DROP
    skipped: list[str] = field(default_factory=list)
    model: str | None = None  # the model whose points were the reference (refined or own)
    min_conf: float | None = None  # depth below this confidence counted as none

    def to_dict(self) -> dict:
        return {"levels": list(LEVELS), "flag_drop": self.flag_drop, "model": self.model,
                "min_conf": self.min_conf,
                "median_image_within_1pct": self.median_within_1pct,
                "images": [i.to_dict() for i in self.images],
                "overall": self.overall.to_dict(),
                "flagged": [i.name for i in self.images if i.flagged],
                "skipped_without_depth_map": self.skipped}


def observation_rows(scene) -> list[np.ndarray]:
    """Per view, rows into ``scene.points`` of every observation (repeated when a point is
    observed more than once in that image), read from the model's tracks."""
    from aacvp_cli.scene.colmap import read_reconstruction

    rec = read_reconstruction(scene.model_dir)
    index = {view.image_id: i for i, view in enumerate(scene.views)}
    owners, point_ids = [], []
    for pid, point in rec.points3D.items():
        for element in point.track.elements:
            if element.image_id in index:
                owners.append(index[element.image_id])
                point_ids.append(pid)
    owners = np.asarray(owners, dtype=np.int64)
    rows = scene.point_index(np.asarray(point_ids, dtype=np.int64))
    order = np.argsort(owners, kind="stable")
    bounds = np.searchsorted(owners[order], np.arange(len(scene.views) + 1))
    return [rows[order[bounds[i]:bounds[i + 1]]] for i in range(len(scene.views))]


def sample_at_points(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                     points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(z, d)``: each world point's z-depth and the map's depth at its nearest pixel centre
    (0 where the point is behind the camera, outside the map or the map has no depth).

    Convention: COLMAP pixels; pixel ``(col, row)`` covers ``[col, col + 1) x [row, row + 1)``.
    """
    uv, z = world_to_pixels(points, K, cam_from_world)
    height, width = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    ok = (z > 0) & np.isfinite(u) & np.isfinite(v)
    ok &= (u >= 0) & (u < width) & (v >= 0) & (v < height)
    cols = np.where(ok, np.floor(np.where(ok, u, 0)), 0).astype(np.int64)
    rows = np.where(ok, np.floor(np.where(ok, v, 0)), 0).astype(np.int64)
    d = np.where(ok, depth[np.minimum(rows, height - 1), np.minimum(cols, width - 1)], 0.0)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    return z, d


def check_view(name: str, depth: np.ndarray | None, K: np.ndarray, cam_from_world: np.ndarray,
               points: np.ndarray) -> SparseImage:
    """The counts of one image; ``depth`` None means no depth map."""
    item = SparseImage(name=name, observations=len(points))
    if depth is None:
        item.status = "missing"
        return item
    z, d = sample_at_points(depth, K, cam_from_world, points)
    front = z[z > 0]
    if front.size:
        item.baseline = int((np.abs(np.median(front) - front) < LEVELS[0] * front).sum())
    measured = d > 0
    rel = np.abs(d[measured] - z[measured]) / z[measured]
    item.measured, item.rel = int(measured.sum()), rel
    item.within = [int((rel < level).sum()) for level in LEVELS]
    if item.observations < MIN_OBSERVATIONS:
        item.status = "few points"
    return item


def map_camera(view, entry, shape) -> np.ndarray:
    """``K`` of the depth map's grid: views.json ``processed`` when it matches the map's size,
    else the full-size ``K`` scaled to the map. Convention: COLMAP pixels (``K[:2] *= s``)."""
    camera = processed_camera(entry)
    if camera is not None and (camera[2], camera[1]) == tuple(shape):
        return camera[0]
    return scaled_K(view.K, (view.width, view.height), (shape[1], shape[0]))


def _flag(images: list[SparseImage], flag_drop: float) -> float:
    judged = [i.shares()[0] for i in images if i.status == "ok"]
    median = float(np.median(judged)) if judged else math.nan
    for item in images:
        low = item.status == "ok" and item.shares()[0] < median - flag_drop
        item.flagged = item.status == "missing" or bool(low)
    return median


def _pool(images: list[SparseImage]) -> SparseImage:
    total = SparseImage(name="overall", observations=sum(i.observations for i in images))
    total.measured = sum(i.measured for i in images)
    total.within = [sum(i.within[k] for i in images) for k in range(len(LEVELS))]
    total.baseline = sum(i.baseline for i in images)
    total.rel = np.concatenate([i.rel for i in images]) if images else np.zeros(0)
    return total


def _run_entries(run: Path) -> dict:
    from aacvp_cli.io.views_json import read_views_json

    path = OutputLayout(run).views_json
    return {r.name: r for r in read_views_json(path).references} if path.is_file() else {}


def sparse_check(project: Path, run: Path | None = None, images: Path | None = None,
                 flag_drop: float = FLAG_DROP, skip_missing: bool = False,
                 on_image=None, model: int | None = None,
                 min_conf: float | None = None) -> SparseReport:
    """Check every registered image's depth map in ``run`` (default ``PROJECT/aacvp``).

    ``skip_missing``: leave images without a depth map out (a run over a subset of images)
    instead of counting their observations as misses. ``min_conf``: depth with a lower
    confidence counts as none (a miss). ``model``: the model ``sparse/<model>``
    (default: see ``scene.colmap.choose_model``). When the run's depth maps were made with
    refined poses (``scene.refine``), the refined model's cameras and points are the reference.
    """
    from aacvp_cli.io.layout import default_output_dir
    from aacvp_cli.scene.colmap import choose_model, load_scene, resolve_project
    from aacvp_cli.scene.refine import posed_project

    project = choose_model(Path(project), model)
    run = (Path(run) if run is not None
           else default_output_dir(resolve_project(project, images).root))
    if not run.is_dir():
        raise InputError(f"No run folder at {run}; run `aacvp reconstruct` first or pass RUN.")
    maps = collect_maps(run)
    posed, images, poses = posed_project(project, images, run)
    scene = load_scene(posed, images=images, out_dir=run, check_images=False)
    if len(scene.points) == 0:
        raise InputError(f"The model of {project} has no sparse points to check against.")
    if not any(view.name in maps for view in scene.views):
        raise InputError(f"None of the {len(maps)} depth maps in {run} belongs to a registered "
                         f"image of {project} (e.g. '{next(iter(maps))}').")
    check_confidence_folder(maps, min_conf)
    report = check_scene(scene, run, maps, flag_drop=flag_drop, skip_missing=skip_missing,
                         on_image=on_image, min_conf=min_conf)
    report.model = str(poses.model_dir)
    return report


def check_scene(scene, run: Path, maps: dict[str, Path] | None = None,
                points: np.ndarray | None = None, views: Sequence[int] | None = None,
                flag_drop: float = FLAG_DROP, skip_missing: bool = False,
                on_image=None, min_conf: float | None = None) -> SparseReport:
    """The sparse check of a loaded ``scene``'s depth maps in ``run``.

    ``maps``: ``{name: file}`` (default: ``collect_maps(run)``); ``points``: (N,) bool over
    ``scene.points``, only the observations of those points count (e.g. a held-out split);
    ``views``: indices into ``scene.views`` to check (default: every view); ``min_conf``:
    depth whose confidence is below it counts as none (an image without a confidence map
    counts as missing).
    """
    maps = collect_maps(run) if maps is None else maps
    entries = _run_entries(run)
    rows_per_view = observation_rows(scene)
    results, skipped = [], []
    for index in range(len(scene.views)) if views is None else views:
        view, rows = scene.views[index], rows_per_view[index]
        if points is not None:
            rows = rows[points[rows]]
        if skip_missing and view.name not in maps:
            skipped.append(view.name)
            continue
        depth = (confident_prediction(maps[view.name], view.name, min_conf)[0]
                 if view.name in maps else None)
        K = map_camera(view, entries.get(view.name), depth.shape) if depth is not None else view.K
        results.append(check_view(view.name, depth, K, view.cam_from_world, scene.points[rows]))
        if on_image is not None:
            on_image(view.name)
    median = _flag(results, flag_drop)
    return SparseReport(results, _pool(results), median, flag_drop, skipped, min_conf=min_conf)
