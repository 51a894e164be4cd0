"""Step functions of the tool: one per command that composes stages (views, depth, adapt,
fuse, reconstruct).

Each takes typed configs and paths and returns a typed result with the paths it wrote;
library code never reads CLI arguments. A step that shows progress takes ``progress``: called
as ``progress(stage)`` around each stage, it returns a context manager that yields the
stage's callback (see :data:`StageProgress`). A step that takes a project path also takes
``model`` (``sparse/<model>``; default: the model with the most registered images): it picks
the model folder once (:func:`select_model`) and hands that on as the project.

- :func:`views`: source views and depth ranges of every image into ``views.json``.
- :func:`depth_maps`: per reference image depth, confidence and preview, ``views.json`` entries
  (with its processed entry: the image grid and ``K`` the depth maps are in) and
  ``run.json``; resumable (see ``inference/outputs.py``). Takes a loaded scene.
- :func:`depth`: :func:`depth_maps` from a project path (the ``depth`` command's step).
- :func:`adapt`: per-project fine-tuning of the network (``training.adapt``).
- :func:`fuse_maps`: the fusion stage on the depth maps of a run folder.
- :func:`fuse`: :func:`fuse_maps` on a project's run folder, checked first (the ``fuse``
  command's step).
- :func:`reconstruct`: adapt (optional), depth, then fusion, from a project path.
- :func:`mesh`: the Poisson surface of a fused cloud (``fusion.mesh``).
- :func:`export_mvsnet` / :func:`export_colmap`: a project (with its planned sources and
  ranges) in the MVSNet layout; a run's depth maps as a COLMAP dense workspace.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from aacvp_cli.config import (
    ColmapExportConfig,
    InferenceConfig,
    MeshConfig,
    MvsnetExportConfig,
)
from aacvp_cli.errors import AacvpError, InputError
from aacvp_cli.inference.runner import ProgressEvent, RunSummary
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.scene.model import Scene

log = logging.getLogger(__name__)

#: ``progress(stage)`` for a stage (``"adapt"``, ``"depth"`` or ``"fusion"``): a context manager
#: held while the stage runs, yielding its callback: ``on_step(info: dict)`` for adapt (see
#: ``training.adapt.adapt``), ``on_progress(event: ProgressEvent)`` for depth,
#: ``on_progress(done: int, total: int, name: str)`` for fusion (or None: no callback).
StageProgress = Callable[[str], AbstractContextManager[Callable[..., None] | None]]


#: ``progress(total)`` of a step that writes images one by one: a context manager held while
#: it writes them (``total``: how many, None when not known before), yielding the callback
#: ``on_image(name)`` called after each (or None: no callback).
ImageProgress = Callable[[int | None], AbstractContextManager[Callable[[str], None] | None]]


def _stage(progress: StageProgress | ImageProgress | None, arg) -> AbstractContextManager:
    return nullcontext(None) if progress is None else progress(arg)


def default_weights() -> Path:
    """The shipped checkpoint (``aacvp_cli/weights/aacvp_synthetic.pt``)."""
    from aacvp_cli.network.checkpoint import DEFAULT_WEIGHTS

    return DEFAULT_WEIGHTS


def resolve_weights(weights: Path | None) -> Path:
    """``weights`` or the shipped checkpoint; ``InputError`` when the file is not there."""
    path = Path(weights).expanduser() if weights is not None else default_weights()
    if path.is_file():
        return path
    if weights is None:
        raise InputError(f"The shipped weights {path} are missing from this installation; "
                         "pass --weights PATH with a checkpoint (e.g. from `aacvp train`).")
    raise InputError(f"The weights file {path} does not exist; pass --weights with a checkpoint.")


def check_config(config: InferenceConfig) -> None:
    """``InputError`` for option values no run can use."""
    if config.max_size < 16:
        raise InputError(f"--max-size must be at least 16 pixels, not {config.max_size}.")
    if config.num_src < 1:
        raise InputError(f"--num-src must be at least 1, not {config.num_src}.")
    if config.max_memory_gb is not None and not config.max_memory_gb > 0:
        raise InputError(f"--max-memory must be a positive number of GB, not "
                         f"{config.max_memory_gb}.")
    if config.tile is not None and config.tile < 16:
        raise InputError(f"--tile must be at least 16 pixels, not {config.tile}.")


def select_model(project: Path, model: int | None) -> Path:
    """The project path a step hands on: ``PROJECT/sparse/<model>`` when ``model`` is given or
    ``sparse/`` holds several models, else ``project`` (``scene.colmap.choose_model``; a model
    folder opens with its project's root, images and run folder)."""
    from aacvp_cli.scene.colmap import choose_model

    return choose_model(project, model)


def run_folder(project: Path, images: Path | None = None, run: Path | None = None) -> Path:
    """The run folder of a project: ``run``, default ``PROJECT/aacvp`` (neither created nor
    checked); ``InputError`` when the project is unusable."""
    from aacvp_cli.io.layout import default_output_dir
    from aacvp_cli.scene.colmap import resolve_project

    paths = resolve_project(project, images)
    return Path(run) if run is not None else default_output_dir(paths.root)


def output_dir(project: Path, images: Path | None = None, out: Path | None = None) -> Path:
    """The run folder of a project (``out``, default ``PROJECT/aacvp``), created and checked
    writable; ``InputError`` when the project or the folder is unusable."""
    from aacvp_cli.io.atomic import ensure_writable_dir

    return ensure_writable_dir(run_folder(project, images, out))


def open_project(project: Path, images: Path | None = None, out: Path | None = None,
                 check_images: bool = False) -> tuple[Scene, Path]:
    """``(scene, out_dir)`` of a project: the loaded scene and a writable output folder.

    ``check_images=False`` (the depth stage's way) lets one unreadable image fail alone.
    """
    from aacvp_cli.scene.colmap import load_scene

    out_dir = output_dir(project, images, out)
    scene = load_scene(project, images=images, out_dir=out_dir, check_images=check_images)
    return scene, out_dir


def resolve_refs(scene: Scene, refs: Sequence[str | int] | None) -> list[int] | None:
    """Indices into ``scene.views`` of image ids or names (None stays None: every image).

    Unknown names raise ``InputError`` with close matches; duplicates go, the order stays.
    """
    return None if refs is None else scene.require_views(refs)


@dataclass
class ViewsResult:
    """What :func:`views` planned and wrote: the scene, one entry per reference (in
    ``scene.views`` order), the ``views.json`` path, the indices of the ``refs`` asked
    about (None: all) and, when asked for, each image's mean sparse reprojection error in
    pixels by name (NaN: no observation) with the limit above which fusion leaves it out."""

    scene: Scene
    entries: list
    path: Path
    shown: list[int] | None = None
    errors: dict[str, float] | None = None
    error_limit: float | None = None


def views(project: Path, images: Path | None = None, out: Path | None = None,
          num_src: int | None = None, depth_range: tuple[float, float] | None = None,
          refs: Sequence[str] | None = None, sparse_errors: bool = False,
          model: int | None = None) -> ViewsResult:
    """Source views and depth range of every registered image, written to ``views.json``.

    Entries a later stage added to an earlier ``views.json`` (the processed grid) are kept
    while they are still valid; an unreadable or foreign file is replaced. ``refs`` (ids or
    names) are resolved before anything is written. ``sparse_errors``: also measure each
    image's sparse reprojection error (``scene.registration``; read again from the model).
    """
    from aacvp_cli.io.layout import OutputLayout
    from aacvp_cli.io.views_json import keep_extra, read_views_json, write_views_json
    from aacvp_cli.scene.plan import plan_references, views_file

    num_src = InferenceConfig().num_src if num_src is None else num_src
    if num_src < 1:
        raise InputError(f"--num-src must be at least 1 (got {num_src}).")
    project = select_model(project, model)
    scene, out_dir = open_project(project, images, out, check_images=True)
    shown = resolve_refs(scene, refs)
    entries = plan_references(scene, num_src=num_src, depth_range=depth_range)
    target = OutputLayout(out_dir).views_json
    if target.is_file():
        try:
            previous = read_views_json(target)
        except InputError:
            previous = None
        keep_extra(entries, previous)
    write_views_json(target, views_file(scene, entries, num_src))
    log.info("Wrote %s (%d references).", target, len(entries))
    result = ViewsResult(scene, entries, target, shown)
    if sparse_errors:
        from aacvp_cli.scene.registration import error_limit, reprojection_errors

        errors = reprojection_errors(scene)
        result.error_limit = error_limit(errors)
        result.errors = {view.name: float(e) for view, e in zip(scene.views, errors, strict=True)}
    return result


def _header(config: InferenceConfig, weights: Path, model, device, levels: int,
            poses=None) -> dict:
    from aacvp_cli.inference.engine import memory_budget_gb, precision_name
    from aacvp_cli.inference.outputs import config_hash, versions
    from aacvp_cli.network.checkpoint import file_sha256

    resolved = dataclasses.replace(config, levels=levels, precision=precision_name(model),
                                   device=str(device),
                                   max_memory_gb=memory_budget_gb(config.max_memory_gb, device))
    sha = file_sha256(weights)
    shaping = {"weights_sha256": sha, "max_size": resolved.max_size, "levels": levels,
               "num_src": resolved.num_src, "precision": resolved.precision,
               "depth_range": resolved.depth_range, "depth": resolved.depth.to_dict()}
    header = {"config": resolved.to_dict(), "weights": str(weights), "weights_sha256": sha,
              "versions": versions(), "threads": _threads(),
              "started": datetime.now(timezone.utc).isoformat()}
    if poses is not None:
        header["poses"] = poses.to_dict()
        if poses.refined:  # maps of other poses are not this run's (the project's own: no key)
            from aacvp_cli.scene.undistort import model_sha256

            shaping["poses"] = model_sha256(poses.model_dir)
    header["config_hash"] = config_hash(shaping)
    return header


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def _prepare(scene: Scene, out_dir: Path, refs, config: InferenceConfig, weights, poses=None):
    """Check the run, plan it, write ``views.json``, load the network and start ``run.json``.

    Returns ``(RunContext, DepthPlan, {view index: reason} of unreadable images)``.
    """
    from aacvp_cli.inference.engine import load_inference_model, resolve_device, set_threads
    from aacvp_cli.inference.outputs import RunRecord
    from aacvp_cli.inference.plan import (
        check_image_files,
        merge_views_json,
        plan_depth,
        resolve_levels,
    )
    from aacvp_cli.inference.runner import RunContext

    check_config(config)
    weights = resolve_weights(weights)
    device = resolve_device(config.device)
    set_threads(config.threads)
    layout = OutputLayout(Path(out_dir))
    bad_images = check_image_files(scene)
    levels = resolve_levels(scene, config.levels, config.max_size)
    plan = plan_depth(scene, refs, config.num_src, config.max_size, config.depth_range)
    merge_views_json(layout.views_json, scene, plan.entries, config.num_src)
    model = load_inference_model(weights, device, config.precision)
    header = _header(config, weights, model, device, levels, poses)
    record = RunRecord(layout.run_json)
    record.start(header)
    ctx = RunContext(scene, layout, model, device, config, levels, header["config_hash"], record)
    return ctx, plan, bad_images


def depth_maps(
    scene: Scene,
    out_dir: Path,
    refs: Sequence[int] | None = None,
    config: InferenceConfig | None = None,
    weights: Path | None = None,
    overwrite: bool = False,
    on_progress: Callable[[ProgressEvent], None] | None = None,
    cluster=None,
    poses=None,
) -> RunSummary:
    """Depth maps of ``refs`` (indices into ``scene.views``; None: every image) into ``out_dir``.

    Failed references are in the summary (and ``run.json``), not raised; problems of the
    whole run (weights, device, options, a scene without points, every image unreadable)
    raise ``InputError``. Load ``scene`` with ``check_images=False`` so that one unreadable
    image fails alone (image files are checked here). ``cluster``: a
    :class:`aacvp_cli.distributed.ray_depth.RayOptions` runs the references on Ray workers.
    ``poses``: the ``scene.refine.PoseChoice`` the scene was loaded with (run.json records it;
    refined poses change the configuration hash).
    """
    from aacvp_cli.inference.engine import peak_device_mb, peak_rss_mb, precision_name
    from aacvp_cli.inference.runner import DepthRunner

    ctx, plan, bad_images = _prepare(scene, out_dir, refs, config or InferenceConfig(), weights,
                                     poses)
    if not overwrite:
        _adopt_checked_maps(ctx, plan)
    summary = RunSummary(out_dir=ctx.layout.root, device=str(ctx.device),
                         precision=precision_name(ctx.model), levels=ctx.levels)
    progress = on_progress or (lambda event: None)
    progress(ProgressEvent("start", total=len(plan.entries) + len(plan.failures)))
    for name, message in plan.failures.items():
        log.debug("%s failed: %s", name, message)
        summary.failed[name] = message
        summary.input_failures.add(name)
        ctx.record.fail_reference(name, message)
        progress(ProgressEvent("failed", name, message=message))
    started = time.perf_counter()
    try:
        if cluster is not None:
            from aacvp_cli.distributed.ray_depth import run_on_ray

            run_on_ray(ctx, plan, bad_images, cluster, overwrite, summary, progress)
        else:
            work = DepthRunner(ctx, progress)
            work.bad_images.update(bad_images)
            work.run(plan.indices, plan.entries, overwrite, summary)
    finally:
        summary.peak_rss_mb = peak_rss_mb()
        summary.peak_device_mb = peak_device_mb(ctx.device)
        ctx.record.set("summary", _summary_dict(summary, time.perf_counter() - started))
    return summary


#: adapt's check folders whose depth maps a depth run of the same folder may take over.
ADAPT_CHECK_TAGS = ("after", "before")


def _adopt_checked_maps(ctx, plan) -> None:
    """Take over the maps adapt's depth check computed in this run folder with the same
    weights and settings (``OUT/adapt_check/{after,before}``) instead of computing them again:
    ``aacvp reconstruct --adapt`` and a depth run with ``adapted.pt`` find 12 maps done."""
    from aacvp_cli.inference.runner import adopt_finished

    for tag in ADAPT_CHECK_TAGS:
        folder = ctx.layout.adapt_check(tag)
        if folder.is_dir():
            adopted = adopt_finished(ctx, plan.entries, folder)
            if adopted:
                log.info("Took over %d depth map%s of adapt's check (%s: same weights and "
                         "settings).", len(adopted), "" if len(adopted) == 1 else "s", folder)


def _summary_dict(summary: RunSummary, seconds: float) -> dict[str, Any]:
    return {"done": len(summary.done), "skipped": len(summary.skipped),
            "failed": len(summary.failed), "seconds": round(seconds, 2),
            "mean_seconds_per_view": summary.mean_seconds,
            "peak_rss_mb": round(summary.peak_rss_mb, 1),
            "peak_device_mb": summary.peak_device_mb, "feature_cache": summary.features,
            **({"cluster": summary.cluster} if summary.cluster else {}),
            "finished": datetime.now(timezone.utc).isoformat()}


@dataclass
class DepthResult:
    """What :func:`depth` did: the loaded scene, the indices into ``scene.views`` of the
    references asked for (None: every image), the run's summary and the poses it used
    (``scene.refine.PoseChoice``)."""

    scene: Scene
    refs: list[int] | None
    summary: RunSummary
    poses: Any = None

    @property
    def names(self) -> list[str] | None:
        """The names of the references asked for (None: every image)."""
        return None if self.refs is None else [self.scene.views[i].name for i in self.refs]


def depth(
    project: Path,
    images: Path | None = None,
    out: Path | None = None,
    refs: Sequence[str | int] | None = None,
    config: InferenceConfig | None = None,
    weights: Path | None = None,
    overwrite: bool = False,
    progress: StageProgress | None = None,
    cluster=None,
    model: int | None = None,
    refine_poses: str | None = None,
) -> DepthResult:
    """Depth maps of ``refs`` (ids or names; None: every image) of ``project`` into ``out``
    (default ``PROJECT/aacvp``): checks the weights, chooses the poses (``refine_poses``:
    ``auto``/``on``/``off``, see ``scene.refine.choose_poses``; None: those the run folder
    already uses, ``auto`` for a run folder that has not decided yet), loads the project (an
    unreadable image fails alone), resolves ``refs`` and runs :func:`depth_maps` inside
    ``progress("depth")``."""
    from aacvp_cli.scene.colmap import load_scene
    from aacvp_cli.scene.refine import has_record, posed_project

    resolve_weights(weights)
    project = select_model(project, model)
    out_dir = output_dir(project, images, out)
    if refine_poses is None and not has_record(out_dir):
        refine_poses = "auto"
    posed, posed_images, poses = posed_project(project, images, out_dir, refine_poses)
    scene = load_scene(posed, images=posed_images, out_dir=out_dir, check_images=False)
    indices = resolve_refs(scene, refs)
    with _stage(progress, "depth") as on_progress:
        summary = depth_maps(scene, out_dir, indices, config, weights, overwrite, on_progress,
                             cluster, poses)
    return DepthResult(scene, indices, summary, poses)


def adapt(project: Path, out: Path | None = None, images: Path | None = None,
          weights: Path | None = None, config=None, threads: int | None = None,
          resume: bool = False, progress: StageProgress | None = None,
          model: int | None = None):
    """Fine-tune ``weights`` (default: the shipped file) on ``project``'s own images and sparse
    points into the run folder ``out`` (default ``PROJECT/aacvp``); returns the
    ``training.adapt.AdaptResult`` (``.kept``: ``.path`` holds the adapted weights).

    ``config`` is an ``AdaptConfig`` (its ``device`` may be ``auto``); ``threads``: torch CPU
    threads (None or 0: leave torch's default). The poses are those the run folder uses
    (``scene.refine.recorded_poses``; ``auto`` in a run folder that has not decided yet).
    The input errors (project, device, weights, too few sparse points) are raised before
    ``progress("adapt")`` is entered.
    """
    import torch

    from aacvp_cli.inference.engine import resolve_device
    from aacvp_cli.scene.refine import has_record, posed_project
    from aacvp_cli.training.adapt import adapt as fine_tune
    from aacvp_cli.training.adapt import prepare_project
    from aacvp_cli.training.config import AdaptConfig

    if threads:
        torch.set_num_threads(threads)
    project = select_model(project, model)
    out_dir = output_dir(project, images, out)
    project, images, poses = posed_project(project, images, out_dir,
                                           None if has_record(out_dir) else "auto")
    config = config or AdaptConfig()
    config = dataclasses.replace(config, device=str(resolve_device(config.device)))
    resolve_weights(weights)
    prepared = prepare_project(project, out_dir, config, images)
    with _stage(progress, "adapt") as on_step:
        result = fine_tune(project, out_dir, config, weights=weights, images=images,
                           on_step=on_step, prepared=prepared, resume=resume)
        if result.kept and config.depth_check:
            if on_step is not None:
                on_step({"status": "checking at the depth stage's resolution"})
            _check_adapted(prepared.scene, out_dir, result, config, weights, threads, poses)
    return result


def _check_adapted(scene: Scene, out_dir: Path, result, config, weights: Path | None,
                   threads: int | None, poses=None) -> None:
    """Score the validation references' held-out points on depth maps at the depth stage's
    own resolution (default ``InferenceConfig``), with the original and with the adapted
    weights (``OUT/adapt_check/{before,after}``); when the adapted ones do not score higher,
    they are not kept: ``adapted.pt`` becomes ``adapted_rejected.pt``. Updates ``result``
    (``depth_check``, ``kept``, ``path``) and ``adapt.json``."""
    from aacvp_cli.evaluation.sparse import check_scene
    from aacvp_cli.io.atomic import atomic_write_text
    from aacvp_cli.training.adapt import validation_points

    started = time.monotonic()
    points = validation_points(scene, config)
    refs = scene.require_views(result.validation_references)
    depth_config = InferenceConfig(device=config.device, threads=threads,
                                   precision=config.precision)
    scores = {}
    for tag, weights_file in (("before", weights), ("after", Path(result.path))):
        run = OutputLayout(out_dir).adapt_check(tag)
        depth_maps(scene, run, refs, depth_config, weights_file, poses=poses)
        report = check_scene(scene, run, points=points, views=refs, skip_missing=True)
        scores[tag] = report.overall.shares()[0]
    result.depth_check = {**scores, "references": len(refs),
                          "observations": report.overall.observations,
                          "seconds": round(time.monotonic() - started, 1)}
    if not scores["after"] > scores["before"]:
        rejected = OutputLayout(out_dir).rejected_weights
        Path(result.path).replace(rejected)
        result.kept, result.path = False, None
        log.info("The adapted weights scored %.3f at the depth stage's resolution against "
                 "%.3f before: not kept (%s).", scores["after"], scores["before"], rejected)
    atomic_write_text(OutputLayout(out_dir).adapt_record, result.to_json())


def fuse_maps(project: Path, out_dir: Path, config=None, *, images: Path | None = None,
              refs: Sequence[str] | None = None, device: str = "cpu",
              scene: Scene | None = None,
              on_progress: Callable[[int, int, str], None] | None = None,
              cloud: Path | None = None, cluster=None):
    """Fuse the depth maps in ``out_dir`` into a cloud (default ``scene.ply``) with the fusion
    stage's ``run_fusion``; returns its ``FusionResult`` (``.cloud`` is the path).

    ``config`` is a ``FusionConfig`` (default: its defaults); ``scene`` skips reloading the
    project. ``cluster`` (``RayOptions``): fuse by clusters of images on Ray
    (:mod:`aacvp_cli.fusion.clusters`; every reference, ``refs`` must be None).
    Imported lazily, so the depth stage works without the fusion stage.
    """
    try:
        from aacvp_cli.config import FusionConfig
        from aacvp_cli.fusion.fuse import run_fusion
    except ImportError as exc:
        raise AacvpError("Fusion is not available in this installation (aacvp_cli.fusion is "
                         "missing); the depth maps are done, rerun with --no-fuse.") from exc
    if cluster is not None:
        from aacvp_cli.distributed.ray_fusion import fuse_on_ray

        if refs is not None:
            raise InputError("Fusion on Ray fuses every image; leave out --refs (or fuse "
                             "without --ray).")
        return fuse_on_ray(Path(project), Path(out_dir), config or FusionConfig(), cluster,
                           images=images, device=device, cloud=cloud, scene=scene,
                           references=None if scene is None else len(scene.views))
    return run_fusion(Path(project), Path(out_dir), config or FusionConfig(), images=images,
                      refs=None if refs is None else list(refs), device=device,
                      on_progress=on_progress, cloud=cloud, scene=scene)


def fuse(project: Path, run: Path | None = None, config=None, *, images: Path | None = None,
         cloud: Path | None = None, device: str = "cpu", threads: int | None = None,
         progress: StageProgress | None = None, cluster=None, model: int | None = None):
    """Fuse the depth maps of ``project``'s run folder ``run`` (default ``PROJECT/aacvp``) into
    ``cloud`` (default ``RUN/scene.ply``): the ``fuse`` command's step.

    Checks first that the run folder holds a ``depth/`` folder and is writable and that
    ``cloud`` is a usable ``.ply`` path (``InputError`` otherwise), sets the torch CPU
    ``threads`` (None: leave them), then runs :func:`fuse_maps` inside ``progress("fusion")``
    on the device that ``device`` (``cpu``, ``cuda``, ``auto``...) names (see
    :func:`fusion_device`). ``config``: a ``FusionConfig`` (default: its defaults); ``cluster``
    (``RayOptions``): fuse by clusters on Ray. Returns the ``FusionResult``.
    """
    from aacvp_cli.fusion.fuse import cloud_target
    from aacvp_cli.inference.engine import set_threads
    from aacvp_cli.io.atomic import ensure_writable_dir
    from aacvp_cli.scene.refine import posed_project

    project = select_model(project, model)
    run_dir = run_folder(project, images, run)
    layout = OutputLayout(run_dir)
    if not layout.depth_dir.is_dir():
        raise InputError(f"No depth/ folder in {run_dir}; run `aacvp depth` or `aacvp "
                         "reconstruct` first, or pass --run DIR with the folder that holds it.")
    ensure_writable_dir(run_dir)
    target = cloud_target(cloud if cloud is not None else layout.cloud)
    project, images, _ = posed_project(project, images, run_dir)
    set_threads(threads)
    with _stage(progress, "fusion") as on_progress:
        return fuse_maps(project, run_dir, config, images=images, device=fusion_device(device),
                         on_progress=on_progress, cloud=target, cluster=cluster)


@dataclass
class ReconstructResult:
    """The depth run's summary, the fusion result (None with ``fuse_cloud=False`` or when no
    depth map is there), the adaptation's result (None without ``adapt_config``) and the
    poses used (``scene.refine.PoseChoice``)."""

    depth: RunSummary
    fusion: Any = None
    adapted: Any = None
    poses: Any = None

    @property
    def cloud(self) -> Path | None:
        return None if self.fusion is None else Path(self.fusion.cloud)


def reconstruct(
    project: Path,
    out: Path | None = None,
    images: Path | None = None,
    refs: Sequence[str] | None = None,
    config: InferenceConfig | None = None,
    weights: Path | None = None,
    overwrite: bool = False,
    fuse_cloud: bool = True,
    fusion_config=None,
    cluster=None,
    adapt_config=None,
    progress: StageProgress | None = None,
    on_stage: Callable[[str, Any], None] | None = None,
    model: int | None = None,
    refine_poses: str = "auto",
) -> ReconstructResult:
    """Depth maps of every image (or of ``refs``: ids or names) of ``project``, then fusion.

    ``refine_poses`` (``auto``, ``on``, ``off``): bundle-adjust the poses into the run folder
    first, in ``auto`` when they reproject the sparse points at ``scene.refine.REFINE_FROM``
    px or more; adapt, depth and fusion then use the refined model.

    ``adapt_config`` (an ``AdaptConfig``): first :func:`adapt` the network on the project
    (with ``config``'s threads); its weights replace ``weights`` when they were kept.
    Fusion runs when ``fuse_cloud`` and at least one depth map is there; with ``cluster``
    (``RayOptions``) both depth and fusion run on Ray. ``progress`` is entered around each
    stage; ``on_stage(stage, result)`` is called as each one ends, with the ``AdaptResult``,
    the depth ``RunSummary`` or the ``FusionResult``.
    """
    from aacvp_cli.scene.refine import posed_project

    config = config or InferenceConfig()
    project = select_model(project, model)
    done = on_stage or (lambda stage, result: None)
    out = output_dir(project, images, out)
    posed, posed_images, poses = posed_project(project, images, out, refine_poses)
    done("poses", poses)
    adapted = None
    if adapt_config is not None:
        adapted = adapt(project, out, images, weights, adapt_config, config.threads,
                        progress=progress)
        done("adapt", adapted)
        if adapted.kept:
            weights = Path(adapted.path)
    run = depth(project, images, out, refs, config, weights, overwrite, progress, cluster)
    summary = run.summary
    done("depth", summary)
    result = ReconstructResult(summary, adapted=adapted, poses=poses)
    if fuse_cloud and (summary.done or summary.skipped):
        with _stage(progress, "fusion") as on_progress:
            result.fusion = fuse_maps(posed, summary.out_dir, fusion_config, images=posed_images,
                                      refs=run.names, device=fusion_device(summary.device),
                                      scene=run.scene, on_progress=on_progress,
                                      cluster=cluster)
        done("fusion", result.fusion)
    return result


def fusion_device(device: str) -> str:
    """The device fusion runs on: a CUDA device when ``device`` names one (or ``auto`` finds
    one), else the CPU. Takes a ``--device`` value or the depth stage's device."""
    from aacvp_cli.inference.engine import resolve_device

    resolved = resolve_device(str(device))
    return str(resolved) if resolved.type == "cuda" else "cpu"


def mesh(cloud: Path, ply: Path | None = None, config: MeshConfig | None = None,
         threads: int | None = None):
    """The screened Poisson surface of the fused ``cloud`` into ``ply`` (default
    ``CLOUD_mesh.ply`` beside it): the ``mesh`` command's step; returns the
    ``fusion.mesh.MeshResult``.

    ``config``: a ``MeshConfig`` (default: its defaults); ``threads``: open3d's (None: every
    core). ``InputError`` when the cloud is missing or ``ply`` would overwrite it.
    """
    from aacvp_cli.fusion.fuse import cloud_target
    from aacvp_cli.fusion.mesh import poisson_mesh

    cloud, config = Path(cloud), config or MeshConfig()
    if not cloud.is_file():
        raise InputError(f"The cloud {cloud} does not exist; run `aacvp fuse` first.")
    target = cloud_target(ply if ply is not None else cloud.with_name(f"{cloud.stem}_mesh.ply"))
    if target.resolve() == cloud.resolve():
        raise InputError(f"--ply {target} would overwrite the input cloud; choose another path.")
    return poisson_mesh(cloud, target, depth=config.depth, trim=config.trim,
                        threads=-1 if threads is None else threads)


@dataclass
class ExportResult:
    """What an export step wrote: the folder and the number of images written into it."""

    out_dir: Path
    images: int


def export_mvsnet(project: Path, out: Path, config: MvsnetExportConfig | None = None, *,
                  images: Path | None = None, run: Path | None = None,
                  progress: ImageProgress | None = None,
                  model: int | None = None) -> ExportResult:
    """``cams/*_cam.txt``, ``images/*.jpg``, ``pair.txt`` and ``image_names.txt`` of every
    registered image of ``project`` into ``out``, as MVSNet-style tools read them (see
    ``scene.export``): the ``export mvsnet`` command's step.

    Loads the project (every image checked; ``run``, default ``PROJECT/aacvp``, is the run
    folder it may undistort into), checks ``out`` is writable, plans the sources and depth
    ranges (``config``: a ``MvsnetExportConfig``), then writes inside ``progress(total)``.
    """
    from aacvp_cli.io.atomic import ensure_writable_dir
    from aacvp_cli.scene.export import export_mvsnet as write_mvsnet
    from aacvp_cli.scene.plan import plan_references

    config = config or MvsnetExportConfig()
    project = select_model(project, model)
    scene, _ = open_project(project, images, run, check_images=True)
    out_dir = ensure_writable_dir(out, "--out")
    # pair.txt lists num_src sources for every reference (readers expect a full list)
    entries = plan_references(scene, num_src=config.num_src, depth_range=config.depth_range,
                              min_sources=None)
    with _stage(progress, len(entries)) as on_image:
        write_mvsnet(scene, entries, out_dir, num_depth=config.num_depth,
                     colmap_pixels=config.colmap_pixels, on_image=on_image)
    return ExportResult(out_dir, len(entries))


def export_colmap(project: Path, out: Path, config: ColmapExportConfig | None = None, *,
                  images: Path | None = None, run: Path | None = None,
                  progress: ImageProgress | None = None,
                  model: int | None = None) -> ExportResult:
    """The COLMAP dense workspace (``images/``, ``sparse/``, ``stereo/``) of the depth maps in
    ``project``'s run folder ``run`` (default ``PROJECT/aacvp``) into ``out`` (see
    ``fusion.colmap_export``): the ``export colmap`` command's step.

    Checks the mask folder of ``config`` (a ``ColmapExportConfig``) and that ``out`` is
    writable, loads the project, then writes inside ``progress(None)``; ``InputError`` when no
    image has a depth map.
    """
    from aacvp_cli.fusion.colmap_export import export_colmap_workspace
    from aacvp_cli.io.atomic import ensure_writable_dir
    from aacvp_cli.scene.colmap import load_scene
    from aacvp_cli.scene.refine import posed_project

    config = config or ColmapExportConfig()
    project = select_model(project, model)
    run_dir = run_folder(project, images, run)
    mask_dir = None if config.mask_dir is None else Path(config.mask_dir)
    if mask_dir is not None and not mask_dir.is_dir():
        raise InputError(f"The mask folder {mask_dir} given with --mask-dir does not exist.")
    out_dir = ensure_writable_dir(out, "--out")
    project, images, _ = posed_project(project, images, run_dir)
    scene = load_scene(project, images=images, out_dir=run_dir)
    written: list[str] = []
    with _stage(progress, None) as on_image:
        def on_written(name: str) -> None:
            written.append(name)
            if on_image is not None:
                on_image(name)

        export_colmap_workspace(scene, run_dir, out_dir, min_conf=config.min_conf,
                                num_neighbours=config.num_neighbours, mask_dir=mask_dir,
                                sfm_pixels=config.sfm_pixels, on_image=on_written)
    return ExportResult(out_dir, len(written))
