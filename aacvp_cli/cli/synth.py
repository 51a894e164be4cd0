"""``aacvp synth``: procedural scenes with exact ground-truth depth, as COLMAP projects.

Importing this module stays cheap: the generator (open3d) is imported when the command runs.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import image_progress
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.config import SYNTH_FAMILIES, SynthConfig, parse_size

#: The defaults of every synth option (the CLI never restates them).
SYNTH = SynthConfig()


def register(app: typer.Typer) -> None:
    """Add the ``synth`` command to ``app``."""

    @app.command("synth")
    @handle_errors
    def synth(
        out: Annotated[Path, typer.Argument(help="Folder for the scenes (OUT/scene_0000, ...).")],
        scenes: Annotated[int, typer.Option("--scenes", "-n", help="Number of scenes.")
                          ] = SYNTH.scenes,
        views: Annotated[int, typer.Option("--views", help="Views per scene.")] = SYNTH.views,
        size: Annotated[str, typer.Option("--size", help="Image size WIDTHxHEIGHT.")
                        ] = "x".join(map(str, SYNTH.size)),
        seed: Annotated[int, typer.Option("--seed", help="Seed of the first scene (+1 each).")
                        ] = SYNTH.seed,
        supersample: Annotated[
            int, typer.Option("--supersample", help="Colour rays per pixel side (anti-aliasing).")
        ] = SYNTH.supersample,
        jobs: Annotated[int, typer.Option("--jobs", "-j", help="Parallel worker processes.")
                    ] = SYNTH.jobs,
        image_format: Annotated[
            str, typer.Option("--image-format", help="png (lossless) or jpg (quality 95).")
        ] = SYNTH.image_format,
        depth_format: Annotated[
            str,
            typer.Option("--depth-format", help="pfm (float32) or png16 (16-bit PNG + scale)."),
        ] = SYNTH.depth_format,
        family: Annotated[
            str, typer.Option("--family", help="; ".join(
                f"{name}: {what}" for name, what in SYNTH_FAMILIES.items()) + ".")
        ] = SYNTH.family,
    ) -> None:
        """Generate synthetic scenes with exact depth: images/, sparse/0/, gt_depth/ each.

        Scene k uses seed SEED+k; finished scenes (with synth.json) are kept, so reruns resume.
        """
        from aacvp_cli.data.synth_projects import synthesize

        config = SynthConfig(scenes=scenes, views=views, size=parse_size(size), seed=seed,
                             supersample=supersample, image_format=image_format,
                             depth_format=depth_format, family=family, jobs=jobs)
        synthesize(out, config, progress=partial(image_progress, "synth", transient=False))
