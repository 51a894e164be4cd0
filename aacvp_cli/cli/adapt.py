"""``aacvp adapt``: fine-tune the network on a project's own photographs (no labels needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import (
    DeviceOpt,
    ImagesOpt,
    ModelOpt,
    OutOpt,
    PhotometricOpt,
    ThreadsOpt,
    WeightsOpt,
)
from aacvp_cli.cli.render import StageBars, print_adapt
from aacvp_cli.training.config import AdaptConfig

#: The defaults of every adapt option (the CLI never restates them).
ADAPT = AdaptConfig()
ProjectArg = Annotated[Path, typer.Argument(help="COLMAP project (default: the current folder).")]
MinutesOpt = Annotated[float, typer.Option("--minutes", min=0.01,
                                           help="Time budget of the fine-tuning.")]


@handle_errors
def adapt_command(
    project: ProjectArg = Path("."),
    out: OutOpt = None,
    images: ImagesOpt = None,
    model: ModelOpt = None,
    weights: WeightsOpt = None,
    minutes: MinutesOpt = ADAPT.minutes,
    held_out: Annotated[float, typer.Option(
        "--held-out", min=0.01, max=0.5,
        help="Share of the sparse points kept out of training, to validate on.")
    ] = ADAPT.held_out,
    photometric: PhotometricOpt = ADAPT.photometric,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the held-out split.")
                    ] = ADAPT.seed,
    pseudo_labels: Annotated[Path | None, typer.Option(
        "--pseudo-labels", help="A run folder of this project fused with --filtered-depth: "
        "its filtered depth supervises instead of the sparse points (self-training).")
    ] = None,
    depth_share: Annotated[float, typer.Option(
        "--depth-share", min=0.0, max=1.0,
        help="Share of the training crops taken from the images at the depth stage's own "
        "resolution (with its finest pyramid levels); the rest come from images at twice "
        "the crop's size.")] = ADAPT.depth_share,
    depth_check: Annotated[bool, typer.Option(
        "--depth-check/--no-depth-check", help="When the adapted weights win at the training "
        "resolution, also compare both weight files on depth maps at the depth stage's own "
        "resolution (the validation references) and keep the adapted ones only if they win "
        "there too.")] = ADAPT.depth_check,
    resume: Annotated[bool, typer.Option(
        "--resume", help="Continue the adaptation saved in OUT (adapt_state.pt) until "
        "--minutes in all.")] = False,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
) -> None:
    """Fine-tune the network on this project's images and sparse points; keep it if it helps.

    Writes OUT/adapted.pt (only when the held-out sparse points score better than before, at
    the training resolution and then on depth maps at the depth stage's own) and
    OUT/adapt.json; use it with --weights OUT/adapted.pt, or run reconstruct --adapt.
    """
    from aacvp_cli.pipeline import adapt

    config = AdaptConfig(minutes=minutes, held_out=held_out, photometric=photometric, seed=seed,
                         device=device, depth_check=depth_check,
                         depth_share=depth_share,
                         pseudo_labels=None if pseudo_labels is None else str(pseudo_labels))
    print_adapt(adapt(project, out, images, weights, config, threads, resume,
                      progress=StageBars(adapt_minutes=minutes), model=model))


def register(app: typer.Typer) -> None:
    app.command("adapt")(adapt_command)
