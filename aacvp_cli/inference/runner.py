"""The per-reference loop of a depth run: resume, feature cache, retries, failures, progress.

Every reference is independent: one that fails (unreadable image, no readable source, any
runtime error) is recorded with its reason and the loop goes on. An unreadable source image
is dropped from the references that use it (with a warning). An out-of-memory error (CUDA,
or a failed host allocation) retries the reference with half the tile budget, kept for the
references after it; during feature extraction with half the cache and smaller feature
chunks; up to ``OOM_RETRIES`` times. ``KeyboardInterrupt``
propagates after the finished outputs and ``run.json`` are on disk, so a rerun resumes.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.config import InferenceConfig
from aacvp_cli.errors import AacvpError, InputError
from aacvp_cli.inference.cache import FeatureCache, neighbour_order
from aacvp_cli.inference.engine import (
    image_features,
    is_out_of_memory,
    memory_budget_gb,
    release_memory,
)
from aacvp_cli.inference.images import grey_levels, load_processed_image
from aacvp_cli.inference.outputs import (
    RunRecord,
    copy_outputs,
    outputs_complete,
    write_outputs,
)
from aacvp_cli.inference.predict import DepthPrediction, ViewInput, predict_depth
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.views_json import ProcessedGrid, ReferenceEntry, read_views_json
from aacvp_cli.scene.model import Scene

log = logging.getLogger(__name__)

OOM_RETRIES = 3
#: Shares of ``max_memory_gb`` for the cost volumes and for the feature cache.
VOLUME_SHARE = 0.4
CACHE_SHARE = 0.4


@dataclass
class ProgressEvent:
    """``kind``: ``start`` (``total`` set), ``done``, ``skipped`` or ``failed`` (one reference)."""

    kind: str
    name: str = ""
    total: int = 0
    seconds: float = 0.0
    message: str = ""


@dataclass
class RunSummary:
    """What a depth run did; ``failed`` maps image names to reasons (``input_failures``: those
    that failed on the user's data, e.g. an unreadable image)."""

    out_dir: Path
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    input_failures: set[str] = field(default_factory=set)
    seconds: dict[str, float] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)
    peak_rss_mb: float = 0.0
    peak_device_mb: float | None = None
    device: str = "cpu"
    precision: str = "fp32"
    levels: int = 0
    features: dict = field(default_factory=dict)  # feature cache: computed, reused, peak MB
    cluster: dict = field(default_factory=dict)  # with --ray: address, workers, chunks

    @property
    def mean_seconds(self) -> float | None:
        return float(np.mean(list(self.seconds.values()))) if self.seconds else None


@dataclass
class RunContext:
    """Everything the loop needs that does not change between references."""

    scene: Scene
    layout: OutputLayout
    model: torch.nn.Module
    device: torch.device
    config: InferenceConfig
    levels: int
    digest: str
    record: RunRecord


class DepthRunner:
    """Runs the references of a plan (see the module docstring)."""

    def __init__(self, ctx: RunContext, on_progress: Callable[[ProgressEvent], None] | None):
        self.ctx = ctx
        self.on_progress = on_progress or (lambda event: None)
        gib = memory_budget_gb(ctx.config.max_memory_gb, ctx.device) * 2**30
        self.volume_budget = int(VOLUME_SHARE * gib)
        self.tile = ctx.config.tile
        self.cache = FeatureCache(self._compute_features, int(CACHE_SHARE * gib))
        self.sizes: dict[int, ProcessedGrid] = {}
        self.bad_images: dict[int, str] = {}
        self.index_of = {v.image_id: i for i, v in enumerate(ctx.scene.views)}

    @functools.cached_property
    def loose_poses(self) -> dict[int, float]:
        """:func:`loose_poses` of the scene, read when the first reference is computed (a
        resumed run whose maps are all done never reads the model for it); empty without
        the photometric refinement."""
        return loose_poses(self.ctx.scene) if self.ctx.config.depth.photometric else {}

    # ----------------------------------------------------------------- features
    def _compute_features(self, index: int) -> list[torch.Tensor]:
        """The image's pyramid features, finest first, then (with the photometric refinement)
        its (h, w) grey image: what the cache holds per image."""
        view = self.ctx.scene.views[index]
        image = load_processed_image(view, self.sizes[index])
        features = image_features(self.ctx.model, image, self.ctx.levels, self.ctx.device)
        if self.ctx.config.depth.photometric:
            features.append(torch.from_numpy(grey_levels(image)))
        return features

    def _view_input(self, index: int, keep: list[int]) -> ViewInput:
        if index in self.bad_images:
            raise InputError(self.bad_images[index])
        try:
            features = self.cache.get(index, keep=keep)
        except InputError as exc:
            self.bad_images[index] = str(exc)
            raise
        size, view = self.sizes[index], self.ctx.scene.views[index]
        grey = features[-1] if self.ctx.config.depth.photometric else None
        if grey is not None:
            features = features[:-1]
        return ViewInput(features, size.K, view.cam_from_world, size.height, size.width, grey)

    def _inputs(self, ref: int, sources: list[int]) -> tuple[ViewInput, list[ViewInput]]:
        keep = [ref, *sources]
        ref_input = self._view_input(ref, keep)
        src_inputs = []
        for index in sources:
            try:
                src_inputs.append(self._view_input(index, keep))
            except InputError as exc:
                log.warning("Skipping source %s of %s: %s", self.ctx.scene.views[index].name,
                            self.ctx.scene.views[ref].name, exc)
        if not src_inputs:
            raise InputError(f"No source image of {self.ctx.scene.views[ref].name} could be "
                             "read; fix or remove the unreadable images.")
        return ref_input, src_inputs

    def _inputs_with_retry(self, ref: int, sources: list[int]):
        """:meth:`_inputs`; out of memory: a smaller cache and feature chunks, then again."""
        for attempt in range(OOM_RETRIES + 1):
            try:
                return self._inputs(ref, sources)
            except (RuntimeError, MemoryError) as exc:
                if not is_out_of_memory(exc) or attempt == OOM_RETRIES:
                    raise
                self.cache.budget_bytes //= 2
                self.cache.clear()
                model = self.ctx.model
                chunk = getattr(model, "feature_chunk_pixels", None) or 1 << 20
                model.feature_chunk_pixels = max(1 << 14, chunk // 2)
                release_memory(self.ctx.device)
                log.warning("Out of memory computing features for %s; retrying with a "
                            "%.0f MB cache and smaller feature chunks.",
                            self.ctx.scene.views[ref].name, self.cache.budget_bytes / 2**20)
        raise AssertionError("unreachable")

    # ---------------------------------------------------------------- one ref
    def _predict(self, entry: ReferenceEntry, ref: ViewInput,
                 sources: list[ViewInput]) -> DepthPrediction:
        """``predict_depth``; out of memory: half the tile budget (kept for the references
        after it), up to ``OOM_RETRIES`` times. A reference in ``loose_poses`` gets the
        network's depth without the photometric refinement (scored, for its confidence)."""
        refine = self.index_of[entry.image_id] not in self.loose_poses
        for attempt in range(OOM_RETRIES + 1):
            try:
                with torch.inference_mode():
                    return predict_depth(self.ctx.model, ref, sources, entry.depth_range,
                                         self.ctx.levels, self.ctx.config.depth,
                                         self.volume_budget, self.tile, refine)
            except (RuntimeError, MemoryError) as exc:
                if not is_out_of_memory(exc) or attempt == OOM_RETRIES:
                    raise
                release_memory(self.ctx.device)
                self.volume_budget //= 2
                self.tile = None if self.tile is None else max(16, self.tile // 2)
                log.warning("Out of memory on %s; retrying with smaller tiles (budget %.0f MB).",
                            entry.name, self.volume_budget / 2**20)
        raise AssertionError("unreachable")

    def _process(self, index: int, entry: ReferenceEntry) -> dict:
        start = time.perf_counter()
        sources = [self.index_of[s.image_id] for s in entry.sources]
        ref, src_inputs = self._inputs_with_retry(index, sources)
        prediction = self._predict(entry, ref, src_inputs)
        paths = write_outputs(self.ctx.layout, entry.name, prediction, entry.depth_range)
        seconds = time.perf_counter() - start
        for t in prediction.levels:
            log.debug("%s: level %d %dx%d D=%d, %d tile%s, %.2f s", entry.name, t.level,
                      t.width, t.height, t.planes, t.tiles, "" if t.tiles == 1 else "s",
                      t.seconds)
        return {"config_hash": self.ctx.digest, "seconds": round(seconds, 3),
                "sources": len(src_inputs),
                "paths": [str(p.relative_to(self.ctx.layout.root)) for p in paths],
                "valid_fraction": round(float(np.mean(prediction.depth > 0)), 4),
                "levels": [t.to_dict() for t in prediction.levels],
                **({} if prediction.photometric_seconds is None else
                   {"photometric_seconds": round(prediction.photometric_seconds, 4)}),
                **({"photometric_skipped_px": round(self.loose_poses[index], 3)}
                   if index in self.loose_poses else {})}

    def _skippable(self, entry: ReferenceEntry, overwrite: bool) -> bool:
        return not overwrite and already_done(self.ctx, entry)

    # --------------------------------------------------------------------- loop
    def run(self, indices: list[int], entries: list[ReferenceEntry], overwrite: bool,
            summary: RunSummary) -> RunSummary:
        """Process ``entries`` (``indices`` into the scene's views) in neighbour order."""
        for index, entry in zip(indices, entries, strict=True):
            self.sizes[index] = _size_of(entry)
            for src in entry.sources:
                view_index = self.index_of[src.image_id]
                self.sizes.setdefault(view_index, _scaled(self.ctx, view_index))
        groups = [[i, *(self.index_of[s.image_id] for s in e.sources)]
                  for i, e in zip(indices, entries, strict=True)]
        try:
            for position in neighbour_order(groups):
                self._run_one(indices[position], entries[position], overwrite, summary)
        finally:
            summary.features = {"computed": self.cache.misses, "reused": self.cache.hits,
                                "peak_mb": round(self.cache.peak_bytes / 2**20, 1)}
        return summary

    def _run_one(self, index: int, entry: ReferenceEntry, overwrite: bool,
                 summary: RunSummary) -> None:
        if self._skippable(entry, overwrite):
            summary.skipped.append(entry.name)
            self.on_progress(ProgressEvent("skipped", entry.name))
            return
        try:
            info = self._process(index, entry)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - one image must not stop the run
            message = _failure_message(exc)
            log.debug("%s failed: %s", entry.name, message, exc_info=True)
            summary.failed[entry.name] = message
            if isinstance(exc, InputError):
                summary.input_failures.add(entry.name)
            self.ctx.record.fail_reference(entry.name, message)
            self.on_progress(ProgressEvent("failed", entry.name, message=message))
            return
        self.ctx.record.finish_reference(entry.name, info)
        summary.done.append(entry.name)
        summary.seconds[entry.name] = info["seconds"]
        summary.written.extend(self.ctx.layout.root / p for p in info["paths"])
        self.on_progress(ProgressEvent("done", entry.name, seconds=info["seconds"]))


def loose_poses(scene: Scene) -> dict[int, float]:
    """``{view index: mean reprojection error (px)}`` of the views whose own sparse points
    reproject at ``scene.refine.REFINE_FROM`` px or more: the photometric refinement trusts
    the poses, and with a pulling pose it moves the depth away from the points (a block of 10
    pavilion_chair cameras turned by 1.3-3.1 px: 0.297 -> 0.277 within 1 %; exact poses
    0.789 -> 0.797), so those references keep the network's depth."""
    from aacvp_cli.scene.refine import REFINE_FROM
    from aacvp_cli.scene.registration import reprojection_errors

    errors = reprojection_errors(scene)
    with np.errstate(invalid="ignore"):
        return {int(i): float(errors[i]) for i in np.flatnonzero(errors >= REFINE_FROM)}


def already_done(ctx: RunContext, entry: ReferenceEntry) -> bool:
    """Whether ``entry``'s outputs are recorded with the run's hash and read back whole."""
    if not ctx.record.finished_with(entry.name, ctx.digest):
        return False
    grid = _size_of(entry)
    return outputs_complete(ctx.layout, entry.name, (grid.width, grid.height))


def adopt_finished(ctx: RunContext, entries: list[ReferenceEntry], source_root: Path) -> list[str]:
    """Take over the outputs of ``entries`` that the run folder ``source_root`` finished with
    this run's configuration hash (the same weights and settings), with the same sources and
    depth range, and that read back whole, unless this run has them already: they are copied
    into this run and recorded in its ``run.json`` with ``adopted_from``. Returns their names.

    Used for adapt's check (``OUT/adapt_check/...``), whose depth maps of the validation
    references are those the depth stage would compute with the same weights.
    """
    source = OutputLayout(Path(source_root))
    record = RunRecord(source.run_json, quiet=True)
    if not source.views_json.is_file() or record.config_hash != ctx.digest:
        return []
    planned = read_views_json(source.views_json)
    adopted = []
    for entry in entries:
        before = planned.by_name(entry.name)
        if (before is None or not record.finished_with(entry.name, ctx.digest)
                or [s.image_id for s in before.sources] != [s.image_id for s in entry.sources]
                or not np.allclose(before.depth_range, entry.depth_range, rtol=1e-9)
                or already_done(ctx, entry)):  # the records first, the files last
            continue
        grid = _size_of(entry)
        if not outputs_complete(source, entry.name, (grid.width, grid.height)):
            continue
        paths = copy_outputs(source, ctx.layout, entry.name)
        info = {**record.references[entry.name], "adopted_from": str(source.root),
                "paths": [str(p.relative_to(ctx.layout.root)) for p in paths]}
        ctx.record.finish_reference(entry.name, info)
        adopted.append(entry.name)
    return adopted


def _size_of(entry: ReferenceEntry) -> ProcessedGrid:
    grid = entry.processed
    if grid is None:
        raise ValueError(f"{entry.name} has no processed grid in views.json (plan it first)")
    return grid


def _scaled(ctx: RunContext, index: int) -> ProcessedGrid:
    from aacvp_cli.inference.images import processed_size

    return processed_size(ctx.scene.views[index], ctx.config.max_size)


def _failure_message(exc: BaseException) -> str:
    if isinstance(exc, AacvpError):
        return str(exc)
    if is_out_of_memory(exc):
        return f"out of memory even with small tiles ({str(exc).splitlines()[0]})"
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".strip()
