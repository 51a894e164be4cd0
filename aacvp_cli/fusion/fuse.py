"""Fuse the depth maps of a run into one coloured point cloud (``aacvp fuse``).

References are processed in image-id order; each is checked against its best
``num_neighbours`` covisible views that have a depth map (:func:`select_sources`); its points
are streamed to the PLY as they are made. Memory: the few views in the :class:`ViewCache`
(``num_neighbours + 2``), one reference's temporaries (chunked), and 1 bit a pixel for views
that hold marks but have not been processed yet. Per view it writes ``masks/<name>.png``
(pixels in the cloud: its own points and pixels fused into earlier references' points) and,
when asked, ``filtered/<name>.pfm`` (the depth map with every other pixel zeroed).

Convention: COLMAP pixels throughout (see :mod:`aacvp_cli.geometry.consistency`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.config import FusionConfig
from aacvp_cli.errors import InputError
from aacvp_cli.fusion.cloud import BoundingBox, FusedMarks, voxel_downsample, voxel_groups
from aacvp_cli.fusion.diagnose import FusionStats, empty_message
from aacvp_cli.fusion.engine import Thresholds, fuse_reference
from aacvp_cli.fusion.inputs import (
    ViewCache,
    ViewInput,
    fusion_neighbours,
    plan_inputs,
    stale_depth_maps,
)
from aacvp_cli.fusion.preview import SplatRenderer, save_preview
from aacvp_cli.io.atomic import atomic_write_bytes
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import write_pfm
from aacvp_cli.io.ply import PlyWriter, read_ply, write_ply
from aacvp_cli.io.run_json import RunRecord
from aacvp_cli.io.views_json import read_views_json
from aacvp_cli.io.vis import (
    VisWriter,
    merge_visibility,
    pad_rows,
    read_vis,
    vis_path,
    write_vis,
)

log = logging.getLogger(__name__)

#: ``on_progress(done, total, image name)`` after each reference.
ProgressFn = Callable[[int, int, str], None]


@dataclass
class FusionResult:
    """What :func:`run_fusion` wrote and measured."""

    cloud: Path
    num_points: int
    bbox: tuple[list[float], list[float]] | None
    fused: list[str]
    missing: list[str]
    min_views: int
    preview: Path | None
    seconds: float
    input_pixels: int
    view_loads: int
    stats: FusionStats = field(repr=False, default_factory=FusionStats)
    misregistered: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "cloud": str(self.cloud), "points": self.num_points, "bbox": self.bbox,
            "fused": len(self.fused), "missing": self.missing, "min_views": self.min_views,
            "preview": None if self.preview is None else str(self.preview),
            "seconds": round(self.seconds, 3), "input_pixels": self.input_pixels,
            "view_loads": self.view_loads, "counts": self.stats.to_dict(),
            "misregistered": self.misregistered,
        }


def _validate(config: FusionConfig) -> None:
    checks = [
        (config.max_reproj > 0, f"--max-reproj must be positive (got {config.max_reproj:g})."),
        (0 < config.max_depth_diff < 1,
         f"--max-depth-diff must be above 0 and below 1 (got {config.max_depth_diff:g})."),
        (config.min_views >= 1, f"--min-views must be at least 1 (got {config.min_views})."),
        (config.num_neighbours >= config.min_views,
         f"--num-neighbours {config.num_neighbours} is below --min-views {config.min_views}: "
         "no pixel could pass; raise --num-neighbours or lower --min-views."),
        (config.max_image_error is None or config.max_image_error > 0,
         f"--max-image-error must be positive (got {config.max_image_error})."),
        (config.min_texture >= 0,
         f"--min-texture must be 0 (off) or positive (got {config.min_texture:g})."),
        (config.max_color_diff is None or config.max_color_diff > 0,
         f"--max-color-diff must be positive (got {config.max_color_diff})."),
        (config.voxel is None or config.voxel > 0,
         f"--voxel must be positive (got {config.voxel})."),
        (config.mask_dir is None or Path(config.mask_dir).is_dir(),
         f"The mask folder {config.mask_dir} given with --mask-dir does not exist."),
    ]
    for ok, message in checks:
        if not ok:
            raise InputError(message)


def _min_views(config: FusionConfig, neighbours: dict[int, list[int]]) -> int:
    available = max(len(n) for n in neighbours.values())
    if available >= config.min_views:
        return config.min_views
    log.warning("Only %d images have depth maps, so a pixel can be checked against %d "
                "neighbour%s: --min-views lowered from %d to %d.", available + 1, available,
                "" if available == 1 else "s", config.min_views, available)
    return available


def _drop_misregistered(scene, inputs: list, references: list, limit: float | None):
    """``(inputs, references, names left out)`` without the images whose sparse points
    reproject worse than ``limit`` pixels (None: the automatic limit; inf: keep all)."""
    from aacvp_cli.scene.registration import error_limit, misregistered, reprojection_errors

    if limit is not None and math.isinf(limit):
        return inputs, references, []
    errors = reprojection_errors(scene)
    used = error_limit(errors) if limit is None else limit
    bad = set(misregistered(errors, used))
    if not bad:
        return inputs, references, []
    names = [scene.views[i].name for i in sorted(bad)]
    kept_refs = [v for v in references if v.index not in bad]
    if not kept_refs:
        raise InputError(f"Every image to fuse reprojects its sparse points with a mean error "
                         f"above {used:.2g} px ({', '.join(names[:5])}): their poses disagree "
                         "with the model; refine them (COLMAP bundle adjustment) or pass "
                         "--max-image-error inf to fuse them anyway.")
    shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
    median = float(np.nanmedian(errors))
    log.warning("%d images reproject their sparse points with a mean error above %.2g px "
                "(the median image: %.2g px), so their poses (or cameras) disagree with the "
                "others and their depth would land beside the surface: left out of fusion (%s). "
                "Refine the poses (COLMAP bundle adjustment) or pass --max-image-error inf to "
                "fuse them anyway.",
                len(names), used, median, shown)
    return [v for v in inputs if v.index not in bad], kept_refs, names


def _check_inputs(layout: OutputLayout, inputs: list, references: list,
                  missing: list[str]) -> None:
    if not references:
        raise InputError(f"No depth maps in {layout.root / 'depth'} for the images to fuse; run "
                         "`aacvp depth` first (or pass --run DIR with the folder that holds "
                         "depth/).")
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        log.warning("No depth map for %d of %d images (%s); fusing the other %d.",
                    len(missing), len(missing) + len(references), shown, len(references))
    if len(inputs) < 2:
        raise InputError(f"Fusion needs the depth maps of at least 2 images; only "
                         f"{inputs[0].name} has one in {layout.root / 'depth'}.")


def _warn_stale(layout: OutputLayout, inputs: list) -> None:
    stale = stale_depth_maps(layout, inputs)
    if stale:
        shown = ", ".join(stale[:5]) + (", ..." if len(stale) > 5 else "")
        log.warning("%d of %d depth maps were not made with the settings of the last depth run "
                    "in run.json (%s); they are fused as they are. Rerun `aacvp reconstruct` "
                    "with --overwrite (or --refs those images) to make them match.",
                    len(stale), len(inputs), shown)


def cloud_target(path: Path) -> Path:
    """Check an output ``.ply`` path: its folder must exist; ``InputError`` otherwise."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise InputError(f"The output {path} must be a .ply file (e.g. --ply scene.ply).")
    if not path.parent.is_dir():
        raise InputError(f"The folder {path.parent} of the output {path.name} does not exist; "
                         "create it or choose another --ply path.")
    if path.is_dir():
        raise InputError(f"The output {path} is a folder; give a .ply file path.")
    return path


def _write_view_outputs(layout: OutputLayout, config: FusionConfig, ref, kept) -> None:
    view = ref.view
    kept = kept.cpu().numpy()
    if config.write_masks:
        ok, data = cv2.imencode(".png", kept.astype(np.uint8) * 255)
        if ok:
            atomic_write_bytes(layout.mask(view.name), data.tobytes())
    if config.filtered_depth:
        depth = ref.depth.cpu().numpy()
        write_pfm(layout.filtered_depth(view.name), np.where(kept, depth, 0.0))


class _Sink:
    """Streams points to the PLY and its ``.vis`` file, the bounding box and (without voxels)
    the preview."""

    def __init__(self, path: Path, renderer: SplatRenderer | None,
                 collect_pixels: bool = False) -> None:
        self.writer, self.renderer, self.bbox = PlyWriter(path), renderer, BoundingBox()
        self.vis = VisWriter(vis_path(path))
        self.pixels: list[tuple[np.ndarray, np.ndarray]] | None = [] if collect_pixels else None

    def write(self, fused) -> None:
        if len(fused.xyz):
            self.writer.write(fused.xyz, fused.normals, fused.colors)
            self.vis.write(fused.visibility)
            if self.pixels is not None:
                self.pixels.append((fused.visibility, fused.pixels))
            self.bbox.add(fused.xyz)
            if self.renderer is not None:
                self.renderer.add(fused.xyz, fused.colors)

    def close(self) -> int:
        self.vis.close()
        return self.writer.close()

    def abort(self) -> None:
        self.writer.abort()
        self.vis.abort()


def _fuse_all(references, neighbours, cache, thresholds, sink, layout, config, on_progress,
              allowed: dict | None = None):
    """Fuse every reference in order; marks go only to references still to come
    (``allowed``: per image name, the only pixels that may seed)."""
    marks, stats = FusedMarks(), FusionStats()
    pending = {view.index for view in references}
    for step, view in enumerate(references, start=1):
        ref = cache.get(view.index)
        others = [cache.get(i) for i in neighbours[view.index]]
        size = (view.width + 2) * (view.height + 2)
        blocked = marks.pop(view.index, size, cache.device)
        if allowed is not None and view.name in allowed:
            only = ~allowed[view.name].to(ref.padded.device)
            blocked = only if blocked is None else blocked | only
        fused = fuse_reference(ref, others, blocked, thresholds)
        pending.discard(view.index)
        for index, pixels in fused.marks:
            if index in pending:
                marks.mark(index, pixels)
        sink.write(fused)
        stats.add_view(ref)
        stats.add_fused(fused)
        _write_view_outputs(layout, config, ref, fused.kept)
        log.debug("%s: %d seeds, %d points", view.name, fused.seeds, len(fused.xyz))
        if on_progress is not None:
            on_progress(step, len(references), view.name)
    return stats


def pixels_path(cloud: Path) -> Path:
    """The side file of a cluster's cloud with each point's images and pixels."""
    return cloud.with_name(cloud.name + ".pixels.npz")


def _save_pixels(path: Path, rows: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """(M, W) image indices and padded-grid pixels (-1 padded to the widest reference)."""
    from aacvp_cli.io.atomic import atomic_open

    rows = rows or [(np.zeros((0, 1), np.int32), np.zeros((0, 1), np.int64))]
    width = max(v.shape[1] for v, _ in rows)
    images = np.concatenate([np.pad(v, ((0, 0), (0, width - v.shape[1])), constant_values=-1)
                             for v, _ in rows]).astype(np.int32)
    pixels = np.concatenate([np.pad(p, ((0, 0), (0, width - p.shape[1])), constant_values=-1)
                             for _, p in rows]).astype(np.int64)
    with atomic_open(path, "wb") as handle:
        np.savez(handle, images=images, pixels=pixels)


def _renderer(view: ViewInput) -> SplatRenderer:
    return SplatRenderer(view.K, view.cam_from_world, view.width, view.height)


def plan_fusion(project: Path, out_dir: Path, config: FusionConfig, images: Path | None,
                refs: list[str] | None, cloud: Path | None, scene=None):
    """What a fusion run fuses: ``(layout, target cloud, scene, inputs, references, missing
    names, misregistered names left out)``, after the checks every run makes (options, output
    path, depth maps there and of the right size, staleness warnings)."""
    _validate(config)
    layout = OutputLayout(Path(out_dir))
    target = cloud_target(Path(cloud) if cloud is not None else layout.cloud)
    if scene is None:
        from aacvp_cli.scene.colmap import load_scene

        scene = load_scene(project, images=images, out_dir=out_dir)
    views = read_views_json(layout.views_json) if layout.views_json.is_file() else None
    inputs, references, missing = plan_inputs(scene, layout, views, refs)
    inputs, references, left_out = _drop_misregistered(scene, inputs, references,
                                                       config.max_image_error)
    _check_inputs(layout, inputs, references, missing)
    _warn_stale(layout, inputs)
    return layout, target, scene, inputs, references, missing, left_out


def run_fusion(
    project: Path, out_dir: Path, config: FusionConfig, images: Path | None = None,
    refs: list[str] | None = None, device="cpu", on_progress: ProgressFn | None = None,
    *, cloud: Path | None = None, scene=None, part: bool = False,
    allowed: dict | None = None,
) -> FusionResult:
    """Fuse ``<out_dir>/depth/*.pfm`` (and confidences) into ``cloud`` (default scene.ply).

    ``refs`` restricts the references to these images (names or ids); every image with a
    depth map can still be a neighbour.
    ``scene`` skips loading the project again when the caller has it. ``part``: this is one
    cluster of a fusion by clusters (:mod:`aacvp_cli.fusion.clusters`): each point's images
    and pixels also go to ``<cloud>.pixels.npz`` and ``run.json`` is left to the caller;
    ``allowed``: image name -> bool padded-grid mask of the only pixels that may seed.
    Raises ``InputError``
    for missing depth maps of all images, grid-size mismatches, a bad output path, and an
    empty result (naming the filter that removed everything). Convention: COLMAP pixels.
    """
    start = time.perf_counter()
    layout, target, scene, inputs, references, missing, left_out = plan_fusion(
        project, out_dir, config, images, refs, cloud, scene)
    neighbours = fusion_neighbours(scene, inputs, references, config.num_neighbours)
    min_views = _min_views(config, neighbours)
    thresholds = Thresholds(config.max_reproj, config.max_depth_diff, min_views,
                            config.max_color_diff)
    cache = ViewCache(inputs, config.num_neighbours + 2, config.min_conf,
                      None if config.mask_dir is None else Path(config.mask_dir), device,
                      config.min_texture, photometric=config.max_color_diff is not None)
    stats, count, bbox, preview = _fuse_to(target, references, neighbours, cache, thresholds,
                                           layout, config, on_progress, part, allowed)
    result = FusionResult(target, count, bbox, [v.name for v in references], missing,
                          min_views, preview, time.perf_counter() - start,
                          sum(v.width * v.height for v in references), cache.loads, stats,
                          left_out)
    if not part:
        _record(layout, config, result)
    return result


def _fuse_to(target, references, neighbours, cache, thresholds, layout, config, on_progress,
             part: bool = False, allowed: dict | None = None):
    """Fuse into ``target`` (voxel-downsampled when asked); (stats, count, bbox, preview)."""
    raw = target if config.voxel is None else target.with_name(f".{target.name}.raw.ply")
    renderer = _renderer(references[0]) if config.preview and config.voxel is None else None
    sink = _Sink(raw, renderer, collect_pixels=part)
    try:
        stats = _fuse_all(references, neighbours, cache, thresholds, sink, layout, config,
                          on_progress, allowed)
    except BaseException:
        sink.abort()
        raise
    if stats.points == 0 and not part:
        sink.abort()
        raise InputError(empty_message(stats, config, thresholds.min_views))
    count, bbox = sink.close(), sink.bbox.as_tuple()
    if sink.pixels is not None:
        _save_pixels(pixels_path(raw), sink.pixels)
    if config.voxel is not None:
        count, bbox, renderer = downsample_cloud(raw, target, config, references[0])
    preview = None
    if renderer is not None:
        photo = cache.get(references[0].index).colors.cpu().numpy()
        preview = save_preview(layout.preview(target.stem), renderer.image(), photo)
    return stats, count, bbox, preview


def downsample_cloud(raw: Path, target: Path, config: FusionConfig, first: ViewInput):
    """Voxel-downsample the raw cloud into ``target`` (its ``.vis``: the union of the merged
    points' images); (count, bbox, renderer or None)."""
    try:
        raw_cloud = read_ply(raw)
        groups, voxels = voxel_groups(raw_cloud.xyz, config.voxel)
        cloud = voxel_downsample(raw_cloud, config.voxel)
        visibility = merge_visibility(groups, pad_rows(read_vis(vis_path(raw))), voxels)
    finally:
        raw.unlink(missing_ok=True)
        vis_path(raw).unlink(missing_ok=True)
    write_ply(target, cloud.xyz, cloud.normals, cloud.colors)
    write_vis(vis_path(target), visibility)
    box = BoundingBox()
    box.add(cloud.xyz)
    renderer = None
    if config.preview:
        renderer = _renderer(first)
        renderer.add(cloud.xyz, cloud.colors)
    return len(cloud), box.as_tuple(), renderer


def _record(layout: OutputLayout, config: FusionConfig, result: FusionResult,
            clusters: dict | None = None) -> None:
    """Merge a ``fusion`` section (config and result) into an existing ``run.json``.

    Without a run record of the depth stage (e.g. depth maps from another tool) nothing is
    written: a ``run.json`` without the depth stage's header would look corrupt to it.
    """
    record = RunRecord(layout.run_json, quiet=True)
    if not record.exists:
        return
    try:
        section = {"config": config.to_dict(), **result.to_dict()}
        if clusters is not None:
            section["clusters"] = clusters
        record.set("fusion", section)
    except OSError as exc:
        log.warning("Could not update %s: %s", layout.run_json, exc.strerror or exc)


__all__ = ["FusionConfig", "FusionResult", "cloud_target", "run_fusion"]
