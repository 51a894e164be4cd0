"""``aacvp adapt``: fine-tune the network on a project's own photographs (no labels needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import console, make_progress
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import (
    DeviceOpt,
    ImagesOpt,
    OutOpt,
    PhotometricOpt,
    ThreadsOpt,
    WeightsOpt,
)
from aacvp_cli.training.config import AdaptConfig

#: The defaults of every adapt option (the CLI never restates them).
ADAPT = AdaptConfig()
ProjectArg = Annotated[Path, typer.Argument(help="COLMAP project (default: the current folder).")]
MinutesOpt = Annotated[float, typer.Option("--minutes", min=0.01,
                                           help="Time budget of the fine-tuning.")]


def run_adapt(project: Path, out: Path | None, images: Path | None, weights: Path | None,
              minutes: float, device: str = "auto", threads: int | None = None,
              held_out: float = ADAPT.held_out, photometric: float = ADAPT.photometric,
              seed: int = ADAPT.seed, resume: bool = False):
    """Adapt under a progress bar and print before/after; returns the ``AdaptResult``."""
    import torch

    from aacvp_cli.inference.engine import resolve_device
    from aacvp_cli.pipeline import output_dir, resolve_weights
    from aacvp_cli.training.adapt import adapt, prepare_project

    if threads:
        torch.set_num_threads(threads)
    out_dir = output_dir(project, images, out)
    cfg = AdaptConfig(minutes=minutes, held_out=held_out, photometric=photometric, seed=seed,
                      device=str(resolve_device(device)))
    resolve_weights(weights)
    prepared = prepare_project(project, out_dir, cfg, images)
    with make_progress() as progress:
        task = progress.add_task("adapting", total=60 * minutes, status="")

        def on_step(info: dict) -> None:
            progress.update(task, completed=min(info["elapsed"], 60 * minutes), status=(
                f"it {info['iteration']}  loss {info['loss']:.3f}  held-out within 1 % "
                f"{info['score']:.3f} (before {info['before']:.3f})"))

        result = adapt(project, out_dir, cfg, weights=weights, images=images, on_step=on_step,
                       prepared=prepared, resume=resume)
    verdict = ("[green]kept[/green]: " + str(result.path)) if result.kept else (
        "[yellow]not kept[/yellow]: the held-out score did not improve; the original weights "
        "stay in use")
    console.print(
        f"held-out sparse points within 1 %: {result.before:.3f} before, {result.after:.3f} "
        f"after ({result.iterations} iterations, {result.minutes:.1f} min, "
        f"{result.held_out_points:,} held-out points); {verdict}", highlight=False)
    return result


@handle_errors
def adapt_command(
    project: ProjectArg = Path("."),
    out: OutOpt = None,
    images: ImagesOpt = None,
    weights: WeightsOpt = None,
    minutes: MinutesOpt = ADAPT.minutes,
    held_out: Annotated[float, typer.Option(
        "--held-out", min=0.01, max=0.5,
        help="Share of the sparse points kept out of training, to validate on.")
    ] = ADAPT.held_out,
    photometric: PhotometricOpt = ADAPT.photometric,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the held-out split.")
                    ] = ADAPT.seed,
    resume: Annotated[bool, typer.Option(
        "--resume", help="Continue the adaptation saved in OUT (adapt_state.pt) until "
        "--minutes in all.")] = False,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
) -> None:
    """Fine-tune the network on this project's images and sparse points; keep it if it helps.

    Writes OUT/adapted.pt (only when the held-out sparse points score better than before)
    and OUT/adapt.json; use it with --weights OUT/adapted.pt, or run reconstruct --adapt.
    """
    run_adapt(project, out, images, weights, minutes, device, threads, held_out, photometric,
              seed, resume)


def register(app: typer.Typer) -> None:
    app.command("adapt")(adapt_command)
