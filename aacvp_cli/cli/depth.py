"""``aacvp depth`` (one or a few reference images) and ``aacvp reconstruct`` (all, then fusion).

Importing this module stays cheap: torch and the pipeline are imported when a command runs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.errors import EXIT_FAILURE, handle_errors
from aacvp_cli.cli.options import (
    RAY,
    CoarseWindowOpt,
    CpusPerWorkerOpt,
    DepthPosesOpt,
    DepthRangeOpt,
    DeviceOpt,
    FarPlanesOpt,
    GpusPerWorkerOpt,
    ImagesOpt,
    LevelsOpt,
    MaxMemoryOpt,
    MaxSizeOpt,
    ModelOpt,
    NumSrcOpt,
    OutOpt,
    OverwriteOpt,
    PhotometricRefineOpt,
    PixelIntervalOpt,
    PlaneMotionOpt,
    PlanesOpt,
    PrecisionOpt,
    PresetOpt,
    ProjectArg,
    RayAddressOpt,
    RayOpt,
    RefineOpt,
    RefinePosesOpt,
    ThreadsOpt,
    TileOpt,
    WeightsOpt,
    WorkersOpt,
    parse_planes,
    ray_options,
)
from aacvp_cli.cli.render import StageBars, print_summary, show_stage
from aacvp_cli.errors import InputError
from aacvp_cli.training.config import AdaptConfig

RefsOpt = Annotated[
    list[str] | None,
    typer.Option("--ref", help="Reference image: COLMAP image id or file name (repeatable, or "
                 "comma-separated)."),
]
SubsetOpt = Annotated[
    list[str] | None,
    typer.Option("--refs", help="Only these images (ids or names; repeatable or "
                 "comma-separated). Default: every registered image."),
]


def _auto_or_int(value: str, option: str) -> int | None:
    if value.strip().lower() == "auto":
        return None
    try:
        return int(value)
    except ValueError:
        raise InputError(f"{option} must be auto or a whole number, not {value!r}.") from None


def build_config(preset: str, levels: str, tile: str, *, max_memory: float | None = None,
                 depth_range: tuple[float, float] | None = None, planes: str | None = None,
                 refine: int | None = None, pixel_interval: float | None = None,
                 coarse_window: int | None = None, far_planes: float | None = None,
                 plane_motion: float | None = None, photometric: bool | None = None,
                 **options):
    """The preset's ``InferenceConfig`` with the options of ``depth`` and ``reconstruct`` applied,
    by their parameter names: ``levels`` and ``tile`` (auto or a number), ``max_memory`` (GB),
    ``depth_range`` (MIN MAX), ``planes`` (COARSE,RESIDUAL), ``refine``, ``pixel_interval``,
    ``coarse_window``, ``far_planes``, ``plane_motion`` and ``photometric`` (the search) and
    every other option that was given (not None), named as its config field. Both commands
    call this, so an option is translated in one place."""
    from aacvp_cli.config import INFERENCE_PRESETS, check_far_planes, check_plane_motion

    if preset not in INFERENCE_PRESETS:
        raise InputError(f"--preset must be one of {', '.join(INFERENCE_PRESETS)}, not "
                         f"{preset!r}.")
    given = {k: v for k, v in options.items() if v is not None}
    if max_memory is not None:
        given["max_memory_gb"] = max_memory
    if depth_range is not None:
        given["depth_range"] = (float(depth_range[0]), float(depth_range[1]))
    search = {} if planes is None else parse_planes(planes)
    if refine is not None:
        if refine < 0:
            raise InputError(f"--refine takes a number of passes, 0 or more, not {refine}.")
        search["refine_passes"] = refine
    if pixel_interval is not None:
        if not 0.05 <= pixel_interval <= 16:
            raise InputError(f"--pixel-interval takes pixels between 0.05 and 16, not "
                             f"{pixel_interval}.")
        search["pixel_interval"] = pixel_interval
    if coarse_window is not None:
        if coarse_window < 0:
            raise InputError(f"--coarse-window takes a number of planes, 0 or more, not "
                             f"{coarse_window}.")
        search["coarse_window"] = coarse_window
    if far_planes is not None:
        search["far_planes"] = check_far_planes(far_planes)
    if plane_motion is not None:
        search["plane_motion"] = check_plane_motion(plane_motion)
    if photometric is not None:
        search["photometric"] = bool(photometric)
    if search:
        given["depth"] = dataclasses.replace(INFERENCE_PRESETS[preset].depth, **search)
    return dataclasses.replace(INFERENCE_PRESETS[preset], levels=_auto_or_int(levels, "--levels"),
                               tile=_auto_or_int(tile, "--tile"), **given)


#: The parameters that ``depth`` and ``reconstruct`` share and ``build_config`` translates.
CONFIG_OPTIONS = ("preset", "levels", "tile", "num_src", "max_size", "max_memory", "precision",
                  "device", "threads", "depth_range", "planes", "refine", "pixel_interval",
                  "coarse_window", "far_planes", "plane_motion", "photometric")


def config_of(arguments: dict):
    """``build_config`` of a command's arguments (its ``locals()``), by ``CONFIG_OPTIONS``."""
    return build_config(**{name: arguments[name] for name in CONFIG_OPTIONS})


def split_refs(values: list[str] | None) -> list[str] | None:
    """``--ref a,b --ref c`` -> ``[a, b, c]`` (None when not given)."""
    if not values:
        return None
    return [part.strip() for value in values for part in value.split(",") if part.strip()]


def register(app: typer.Typer) -> None:
    """Add the ``depth`` and ``reconstruct`` commands to ``app``."""
    app.command("depth")(depth_command)
    app.command("reconstruct")(reconstruct_command)


@handle_errors
def depth_command(
    project: ProjectArg = Path("."),
    ref: RefsOpt = None,
    out: OutOpt = None,
    images: ImagesOpt = None,
    model: ModelOpt = None,
    weights: WeightsOpt = None,
    preset: PresetOpt = "default",
    num_src: NumSrcOpt = None,
    planes: PlanesOpt = None,
    refine: RefineOpt = None,
    pixel_interval: PixelIntervalOpt = None,
    coarse_window: CoarseWindowOpt = None,
    far_planes: FarPlanesOpt = None,
    plane_motion: PlaneMotionOpt = None,
    photometric: PhotometricRefineOpt = None,
    max_size: MaxSizeOpt = None,
    levels: LevelsOpt = "auto",
    tile: TileOpt = "auto",
    max_memory: MaxMemoryOpt = None,
    precision: PrecisionOpt = None,
    depth_range: DepthRangeOpt = None,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
    overwrite: OverwriteOpt = False,
    refine_poses: DepthPosesOpt = None,
) -> None:
    """Depth map of one reference image (--ref: id or name) with its sources and range.

    Writes depth/, confidence/ and preview/ files of the image, its views.json entry and run.json
    under --run (default PROJECT/aacvp), with the poses the run folder uses (refined where
    they needed it: --refine-poses).
    """
    refs = split_refs(ref)
    if not refs:
        raise InputError("Pass --ref ID|NAME with the reference image (or run `aacvp "
                         "reconstruct` for every image).")
    from aacvp_cli.pipeline import depth

    config = config_of(locals())
    result = depth(project, images, out, refs, config, weights, overwrite,
                   progress=StageBars(echo_failures=len(refs) > 1, transient=True), model=model,
                   refine_poses=refine_poses)
    summary = result.summary
    show_stage("poses", result.poses)  # refined: the run folder's choice (reconstruct)
    if len(refs) == 1 and summary.failed and summary.input_failures:
        raise InputError(next(iter(summary.failed.values())))
    print_summary(summary)
    if summary.failed:
        raise typer.Exit(EXIT_FAILURE)


@handle_errors
def reconstruct_command(
    project: ProjectArg = Path("."),
    out: OutOpt = None,
    images: ImagesOpt = None,
    model: ModelOpt = None,
    refs: SubsetOpt = None,
    weights: WeightsOpt = None,
    preset: PresetOpt = "default",
    num_src: NumSrcOpt = None,
    planes: PlanesOpt = None,
    refine: RefineOpt = None,
    pixel_interval: PixelIntervalOpt = None,
    coarse_window: CoarseWindowOpt = None,
    far_planes: FarPlanesOpt = None,
    plane_motion: PlaneMotionOpt = None,
    photometric: PhotometricRefineOpt = None,
    max_size: MaxSizeOpt = None,
    levels: LevelsOpt = "auto",
    tile: TileOpt = "auto",
    max_memory: MaxMemoryOpt = None,
    precision: PrecisionOpt = None,
    depth_range: DepthRangeOpt = None,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
    overwrite: OverwriteOpt = False,
    refine_poses: RefinePosesOpt = "auto",
    no_fuse: Annotated[bool, typer.Option("--no-fuse", help="Stop after the depth maps.")] = False,
    adapt: Annotated[float | None, typer.Option(
        "--adapt", min=0.01, help="First fine-tune the network on this project for this many "
        "minutes (aacvp adapt); its weights are used when they validate better.")] = None,
    ray: RayOpt = False,
    ray_address: RayAddressOpt = None,
    workers: WorkersOpt = None,
    cpus_per_worker: CpusPerWorkerOpt = RAY.cpus_per_worker,
    gpus_per_worker: GpusPerWorkerOpt = RAY.gpus_per_worker,
) -> None:
    """Depth maps of every registered image (or --refs), then the fused cloud (scene.ply).

    Resumable: a rerun skips images whose outputs exist and match run.json's config hash.
    """
    from aacvp_cli.pipeline import reconstruct

    config = config_of(locals())
    cluster = ray_options(ray, ray_address, workers, cpus_per_worker, gpus_per_worker)
    result = reconstruct(project, out, images, split_refs(refs), config, weights, overwrite,
                         fuse_cloud=not no_fuse, cluster=cluster,
                         adapt_config=None if adapt is None else AdaptConfig(minutes=adapt,
                                                                             device=device),
                         progress=StageBars(adapt_minutes=adapt), on_stage=show_stage,
                         model=model, refine_poses=refine_poses)
    if result.depth.failed:
        raise typer.Exit(EXIT_FAILURE)
