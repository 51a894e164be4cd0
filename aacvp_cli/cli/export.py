"""``aacvp export ...``: write a project in the formats of other tools.

The ``export`` group is the Typer sub-app :data:`export_app`; a new format is one more
``@export_app.command("name")`` function (here, or in a module that imports ``export_app``
and is imported by :func:`register`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import image_progress
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import (
    DepthRangeOpt,
    ImagesOpt,
    ProjectArg,
    RunOpt,
    WorkOpt,
    renamed,
)
from aacvp_cli.errors import InputError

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
    run: RunOpt = None,
    work: WorkOpt = None,
    num_src: Annotated[int, typer.Option("--num-src", min=1, help="Sources per reference in "
                                         "pair.txt.")] = 10,
    depth_range: DepthRangeOpt = None,
    num_depth: Annotated[int, typer.Option("--num-depth", min=2, help="DEPTH_NUM written to "
                                           "the cameras.")] = 192,
    colmap_pixels: Annotated[bool, typer.Option("--colmap-pixels", help="Keep COLMAP's K "
                             "(pixel centres at +0.5) instead of MVSNet's integer centres.")]
    = False,
) -> None:
    """Write cams/*_cam.txt, images/*.jpg and pair.txt as MVSNet-style tools read them."""
    from aacvp_cli.io.atomic import ensure_writable_dir
    from aacvp_cli.pipeline import open_project
    from aacvp_cli.scene.export import export_mvsnet
    from aacvp_cli.scene.plan import plan_references

    run = renamed(run, work, "--run", "--work")
    scene, _ = open_project(project, images, run, check_images=True)
    out_dir = ensure_writable_dir(out, "--out")
    entries = plan_references(scene, num_src=num_src, depth_range=depth_range)
    with image_progress("export", total=len(entries)) as on_image:
        export_mvsnet(scene, entries, out_dir, num_depth=num_depth, colmap_pixels=colmap_pixels,
                      on_image=on_image)


@export_app.command("colmap")
@handle_errors
def export_colmap_command(
    out: ExportOutOpt,
    project: ProjectArg = Path("."),
    images: ImagesOpt = None,
    run: RunOpt = None,
    work: WorkOpt = None,
    min_conf: Annotated[float, typer.Option("--min-conf", help="Depth with a lower confidence "
                        "is written as 0.")] = 0.1,
    num_neighbours: Annotated[int, typer.Option("--num-neighbours", min=1, help="Neighbours per "
                              "image in patch-match.cfg.")] = 10,
    mask_dir: Annotated[Path | None, typer.Option("--mask-dir", help="Per-image masks "
                        "<name>.png (white = keep).")] = None,
    sfm_pixels: Annotated[bool, typer.Option("--sfm-pixels", help="Keep the sparse model's K "
                          "(pixel centres at +0.5); by default the principal point moves by "
                          "-0.5 for COLMAP's dense code, which puts centres at integers.")]
    = False,
) -> None:
    """Write a COLMAP dense workspace (images/, sparse/, stereo/) from our depth maps.

    Then `colmap stereo_fusion --input_type geometric`, `colmap poisson_mesher` or OpenMVS's
    InterfaceCOLMAP read it.
    """
    from aacvp_cli.fusion.colmap_export import export_colmap_workspace
    from aacvp_cli.io.atomic import ensure_writable_dir
    from aacvp_cli.io.layout import default_output_dir
    from aacvp_cli.scene.colmap import load_scene, resolve_project

    run = renamed(run, work, "--run", "--work")
    paths = resolve_project(project, images)
    run_dir = Path(run) if run is not None else default_output_dir(paths.root)
    if mask_dir is not None and not mask_dir.is_dir():
        raise InputError(f"The mask folder {mask_dir} given with --mask-dir does not exist.")
    out_dir = ensure_writable_dir(out, "--out")
    scene = load_scene(project, images=images, out_dir=run_dir)
    with image_progress("export") as on_image:
        export_colmap_workspace(scene, run_dir, out_dir, min_conf=min_conf,
                                num_neighbours=num_neighbours, mask_dir=mask_dir,
                                sfm_pixels=sfm_pixels, on_image=on_image)


def register(app: typer.Typer) -> None:
    """Add the ``export`` group to ``app``."""
    app.add_typer(export_app, name="export")
