"""``aacvp depth`` (one or a few reference images) and ``aacvp reconstruct`` (all, then fusion).

Importing this module stays cheap: torch and the pipeline are imported when a command runs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from aacvp_cli.cli.console import console, make_progress
from aacvp_cli.cli.errors import EXIT_FAILURE, handle_errors
from aacvp_cli.cli.options import (
    CpusPerWorkerOpt,
    DepthRangeOpt,
    DeviceOpt,
    GpusPerWorkerOpt,
    ImagesOpt,
    LevelsOpt,
    MaxMemoryOpt,
    MaxSizeOpt,
    NumSrcOpt,
    OutOpt,
    OverwriteOpt,
    PrecisionOpt,
    PresetOpt,
    ProjectArg,
    RayAddressOpt,
    RayOpt,
    ThreadsOpt,
    TileOpt,
    WeightsOpt,
    WorkersOpt,
    ray_options,
)
from aacvp_cli.errors import InputError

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
                 depth_range: tuple[float, float] | None = None, **options):
    """The preset's ``InferenceConfig`` with the options of ``depth`` and ``reconstruct`` applied,
    by their parameter names: ``levels`` and ``tile`` (auto or a number), ``max_memory`` (GB),
    ``depth_range`` (MIN MAX) and every other option that was given (not None), named as its
    config field. Both commands call this, so an option is translated in one place."""
    from aacvp_cli.config import INFERENCE_PRESETS

    if preset not in INFERENCE_PRESETS:
        raise InputError(f"--preset must be one of {', '.join(INFERENCE_PRESETS)}, not "
                         f"{preset!r}.")
    given = {k: v for k, v in options.items() if v is not None}
    if max_memory is not None:
        given["max_memory_gb"] = max_memory
    if depth_range is not None:
        given["depth_range"] = (float(depth_range[0]), float(depth_range[1]))
    return dataclasses.replace(INFERENCE_PRESETS[preset], levels=_auto_or_int(levels, "--levels"),
                               tile=_auto_or_int(tile, "--tile"), **given)


def split_refs(values: list[str] | None) -> list[str] | None:
    """``--ref a,b --ref c`` -> ``[a, b, c]`` (None when not given)."""
    if not values:
        return None
    return [part.strip() for value in values for part in value.split(",") if part.strip()]


class ProgressView:
    """The progress bar over references: n/N, ETA and s/view in its status column; a failed
    image is printed above the bar as it happens (unless ``echo_failures`` is False)."""

    def __init__(self, progress, label: str, echo_failures: bool = True):
        self.progress, self.label, self.task = progress, label, None
        self.echo_failures = echo_failures
        self.seconds: list[float] = []

    def __call__(self, event) -> None:
        if event.kind == "start":
            self.task = self.progress.add_task(self.label, total=event.total, status="")
            return
        if event.kind == "done":
            self.seconds.append(event.seconds)
        if event.kind == "failed" and self.echo_failures:
            console.print(f"[red]failed[/red] {escape(event.name)}: {escape(event.message)}",
                          highlight=False)
        mean = f"{sum(self.seconds) / len(self.seconds):.2f} s/view" if self.seconds else ""
        status = {"done": "", "skipped": "skipped ", "failed": "FAILED "}[event.kind]
        extra = f"  ({event.message})" if event.kind == "done" and event.message else ""
        self.progress.update(self.task, advance=1,
                             status=escape(f"{mean}  {status}{event.name}{extra}".strip()))


def run_depth_stage(project, images, out, refs, config, weights, overwrite, echo=True,
                    transient=False, cluster=None):
    """Load the project, resolve ``refs`` and run the depth stage under a progress bar
    (on Ray workers with ``cluster``)."""
    from aacvp_cli.pipeline import depth_maps, open_project, resolve_refs, resolve_weights

    resolve_weights(weights)
    scene, out_dir = open_project(project, images, out)
    indices = resolve_refs(scene, refs)
    with make_progress(transient=transient) as progress:
        summary = depth_maps(scene, out_dir, indices, config, weights, overwrite,
                             ProgressView(progress, "depth", echo), cluster=cluster)
    return scene, summary


def print_summary(summary) -> None:
    """The final table: images done / skipped / failed, s/view, peak memory, outputs."""
    from rich.table import Table

    table = Table(show_header=False, show_edge=False, pad_edge=False, box=None)
    table.add_column(style="bold")
    table.add_column()
    mean = summary.mean_seconds
    peak = f"{summary.peak_rss_mb:.0f} MB RSS"
    if summary.peak_device_mb is not None:
        peak += f", {summary.peak_device_mb:.0f} MB on the GPU"
    rows = [("images", f"{len(summary.done)} done, {len(summary.skipped)} skipped (finished "
             f"before), {len(summary.failed)} failed"),
            ("time", "-" if mean is None else f"{mean:.2f} s/view"),
            ("peak memory", peak),
            ("ran on", f"{summary.device}, {summary.precision}, {summary.levels + 1} levels"),
            ("outputs", f"{summary.out_dir}/{{depth,confidence,preview}}/, views.json, run.json")]
    for row in rows:
        table.add_row(*row)
    console.print(table)
    if summary.failed:
        failures = Table(title="failed images", title_justify="left", show_edge=False)
        failures.add_column("image")
        failures.add_column("reason", overflow="fold")
        for name, reason in summary.failed.items():
            failures.add_row(name, reason)
        console.print(failures)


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
    weights: WeightsOpt = None,
    preset: PresetOpt = "default",
    num_src: NumSrcOpt = None,
    max_size: MaxSizeOpt = None,
    levels: LevelsOpt = "auto",
    tile: TileOpt = "auto",
    max_memory: MaxMemoryOpt = None,
    precision: PrecisionOpt = None,
    depth_range: DepthRangeOpt = None,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Depth map of one reference image (--ref: id or name) with its sources and range.

    Writes depth/, confidence/ and preview/ files of the image, its views.json entry and run.json
    under --run (default PROJECT/aacvp).
    """
    refs = split_refs(ref)
    if not refs:
        raise InputError("Pass --ref ID|NAME with the reference image (or run `aacvp "
                         "reconstruct` for every image).")
    config = build_config(preset, levels, tile, num_src=num_src, max_size=max_size,
                          max_memory=max_memory, precision=precision, device=device,
                          threads=threads, depth_range=depth_range)
    _, summary = run_depth_stage(project, images, out, refs, config, weights, overwrite,
                                 echo=len(refs) > 1, transient=True)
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
    refs: SubsetOpt = None,
    weights: WeightsOpt = None,
    preset: PresetOpt = "default",
    num_src: NumSrcOpt = None,
    max_size: MaxSizeOpt = None,
    levels: LevelsOpt = "auto",
    tile: TileOpt = "auto",
    max_memory: MaxMemoryOpt = None,
    precision: PrecisionOpt = None,
    depth_range: DepthRangeOpt = None,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
    overwrite: OverwriteOpt = False,
    no_fuse: Annotated[bool, typer.Option("--no-fuse", help="Stop after the depth maps.")] = False,
    adapt: Annotated[float | None, typer.Option(
        "--adapt", min=0.01, help="First fine-tune the network on this project for this many "
        "minutes (aacvp adapt); its weights are used when they validate better.")] = None,
    ray: RayOpt = False,
    ray_address: RayAddressOpt = None,
    workers: WorkersOpt = None,
    cpus_per_worker: CpusPerWorkerOpt = 1.0,
    gpus_per_worker: GpusPerWorkerOpt = 0.0,
) -> None:
    """Depth maps of every registered image (or --refs), then the fused cloud (scene.ply).

    Resumable: a rerun skips images whose outputs exist and match run.json's config hash.
    """
    if adapt is not None:
        from aacvp_cli.cli.adapt import run_adapt

        result = run_adapt(project, out, images, weights, adapt, device, threads)
        if result.kept:
            weights = Path(result.path)
    config = build_config(preset, levels, tile, num_src=num_src, max_size=max_size,
                          max_memory=max_memory, precision=precision, device=device,
                          threads=threads, depth_range=depth_range)
    cluster = ray_options(ray, ray_address, workers, cpus_per_worker, gpus_per_worker)
    scene, summary = run_depth_stage(project, images, out, split_refs(refs), config, weights,
                                     overwrite, cluster=cluster)
    print_summary(summary)
    if not no_fuse and (summary.done or summary.skipped):
        _fuse_stage(project, images, summary, scene, split_refs(refs), cluster)
    if summary.failed:
        raise typer.Exit(EXIT_FAILURE)


def _fuse_stage(project, images, summary, scene, refs, cluster=None) -> None:
    from aacvp_cli.pipeline import fuse, fusion_device, resolve_refs

    indices = resolve_refs(scene, refs)
    names = None if indices is None else [scene.views[i].name for i in indices]
    with make_progress() as progress:
        task = progress.add_task("fusion", total=None, status="")

        def on_progress(done: int, total: int, name: str) -> None:
            progress.update(task, completed=done, total=total, status=name)

        result = fuse(project, summary.out_dir, images=images, refs=names, scene=scene,
                      device=fusion_device(summary.device), on_progress=on_progress,
                      cluster=cluster)
    console.print(f"[bold]cloud[/bold]: {escape(str(result.cloud))} "
                  f"({result.num_points:,} points)",
                  highlight=False)
