"""``aacvp export ...``: write a project in the formats of other tools.

The ``export`` group is the Typer sub-app :data:`export_app`; a new format is one more
``@export_app.command("name")`` function (here, or in a module that imports ``export_app``
and is imported by :func:`register`).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import image_progress
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import (
    DepthRangeOpt,
    ImagesOpt,
    ModelOpt,
    ProjectArg,
    RunOpt,
    WorkOpt,
    renamed,
)
from aacvp_cli.config import ColmapExportConfig, MvsnetExportConfig

#: The defaults of every export option (the CLI never restates them).
MVSNET, COLMAP = MvsnetExportConfig(), ColmapExportConfig()

export_app = typer.Typer(
    name="export",
    help="Export a project for other tools (MVSNet cameras and pairs, COLMAP workspace).",
    no_args_is_help=True,
)

ExportOutOpt = Annotated[Path, typer.Option("--out", "-o", help="Folder to write the export to.")]


@export_app.command("mvsnet")
@handle_errors
def export_mvsnet_command(
    out: ExportOutOpt,
    project: ProjectArg = Path("."),
    images: ImagesOpt = None,
    model: ModelOpt = None,
    run: RunOpt = None,
    work: WorkOpt = None,
    num_src: Annotated[int, typer.Option("--num-src", min=1, help="Sources per reference in "
                                         "pair.txt.")] = MVSNET.num_src,
    depth_range: DepthRangeOpt = MVSNET.depth_range,
    num_depth: Annotated[int, typer.Option("--num-depth", min=2, help="DEPTH_NUM written to "
                                           "the cameras.")] = MVSNET.num_depth,
    colmap_pixels: Annotated[bool, typer.Option("--colmap-pixels", help="Keep COLMAP's K "
                             "(pixel centres at +0.5) instead of MVSNet's integer centres.")]
    = MVSNET.colmap_pixels,
) -> None:
    """Write cams/*_cam.txt, images/*.jpg and pair.txt as MVSNet-style tools read them."""
    from aacvp_cli.pipeline import export_mvsnet

    run = renamed(run, work, "--run", "--work")
    config = MvsnetExportConfig(num_src=num_src, depth_range=depth_range, num_depth=num_depth,
                                colmap_pixels=colmap_pixels)
    export_mvsnet(project, out, config, images=images, run=run,
                  progress=partial(image_progress, "export"), model=model)


@export_app.command("colmap")
@handle_errors
def export_colmap_command(
    out: ExportOutOpt,
    project: ProjectArg = Path("."),
    images: ImagesOpt = None,
    model: ModelOpt = None,
    run: RunOpt = None,
    work: WorkOpt = None,
    min_conf: Annotated[float, typer.Option("--min-conf", help="Depth with a lower confidence "
                        "is written as 0.")] = COLMAP.min_conf,
    num_neighbours: Annotated[int, typer.Option("--num-neighbours", min=1, help="Neighbours per "
                              "image in patch-match.cfg.")] = COLMAP.num_neighbours,
    mask_dir: Annotated[Path | None, typer.Option("--mask-dir", help="Per-image masks "
                        "<name>.png (white = keep).")] = COLMAP.mask_dir,
    sfm_pixels: Annotated[bool, typer.Option("--sfm-pixels", help="Keep the sparse model's K "
                          "(pixel centres at +0.5); by default the principal point moves by "
                          "-0.5 for COLMAP's dense code, which puts centres at integers.")]
    = COLMAP.sfm_pixels,
) -> None:
    """Write a COLMAP dense workspace (images/, sparse/, stereo/) from our depth maps.

    Then `colmap stereo_fusion --input_type geometric`, `colmap poisson_mesher` or OpenMVS's
    InterfaceCOLMAP read it.
    """
    from aacvp_cli.pipeline import export_colmap

    run = renamed(run, work, "--run", "--work")
    config = ColmapExportConfig(min_conf=min_conf, num_neighbours=num_neighbours,
                                mask_dir=None if mask_dir is None else str(mask_dir),
                                sfm_pixels=sfm_pixels)
    export_colmap(project, out, config, images=images, run=run,
                  progress=partial(image_progress, "export"), model=model)


def register(app: typer.Typer) -> None:
    """Add the ``export`` group to ``app``."""
    app.add_typer(export_app, name="export")
