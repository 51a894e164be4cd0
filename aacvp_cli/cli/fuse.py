"""``aacvp fuse`` (depth maps on disk -> one coloured cloud) and ``aacvp mesh`` (cloud -> surface).

Importing this module stays cheap: torch, open3d and the fusion stage load when a command runs.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from aacvp_cli.cli.console import console, state
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import (
    RAY,
    CpusPerWorkerOpt,
    DeviceOpt,
    ImagesOpt,
    ModelOpt,
    PlyOpt,
    ProjectArg,
    RayAddressOpt,
    RayOpt,
    RunOpt,
    ThreadsOpt,
    WorkersOpt,
    WorkOpt,
    ray_options,
    renamed,
)
from aacvp_cli.cli.render import StageBars
from aacvp_cli.config import FusionConfig, MeshConfig

#: The defaults of every fusion and mesh option (the CLI never restates them).
FUSION, MESH = FusionConfig(), MeshConfig()

log = logging.getLogger("aacvp_cli.cli.fuse")

MinConfOpt = Annotated[
    float, typer.Option("--min-conf", help="Pixels with a lower confidence are not used.")
]
MinTextureOpt = Annotated[
    float, typer.Option("--min-texture", help="Pixels whose grey level varies less than this "
                        "over 5x5 pixels (standard deviation, 0-255) are not used: plain "
                        "backgrounds and walls, where depth is a guess. 0: off.")
]
MaxColorDiffOpt = Annotated[
    float | None, typer.Option("--max-color-diff", help="A neighbour agrees only if it sees "
                               "the point within this many grey levels (0-255) of the "
                               "reference: catches depth that bleeds over outlines. Default: "
                               "off.")
]
MaxImageErrorOpt = Annotated[
    float | None, typer.Option("--max-image-error", help="Leave out images whose sparse points "
                               "reproject with a larger mean error (pixels): their poses "
                               "disagree with the model. Default: 3x the median image, at "
                               "least 1; inf keeps every image.")
]
NeighboursOpt = Annotated[
    int, typer.Option("--num-neighbours", help="Neighbour views checked per image (best "
                      "covisibility first).")
]
MaskDirOpt = Annotated[
    Path | None,
    typer.Option("--mask-dir", help="Folder of per-image masks <name>.png (white = keep)."),
]


def _summary(result) -> str:
    low, high = result.bbox
    box = " - ".join("(" + " ".join(f"{v:.4g}" for v in corner) + ")" for corner in (low, high))
    rate = result.input_pixels / max(result.seconds, 1e-9) / 1e6
    return (f"[bold]{escape(str(result.cloud))}[/bold]: {result.num_points:,} points from "
            f"{len(result.fused)} images, bbox {box}; {result.seconds:.1f} s "
            f"({rate:.1f} M input pixels/s)")


@handle_errors
def fuse_command(
    project: ProjectArg = Path("."),
    ply: PlyOpt = None,
    run: RunOpt = None,
    images: ImagesOpt = None,
    model: ModelOpt = None,
    work: WorkOpt = None,
    min_conf: MinConfOpt = FUSION.min_conf,
    min_texture: MinTextureOpt = FUSION.min_texture,
    max_color_diff: MaxColorDiffOpt = FUSION.max_color_diff,
    max_image_error: MaxImageErrorOpt = FUSION.max_image_error,
    max_reproj: Annotated[float, typer.Option("--max-reproj", help="Largest round-trip "
                          "reprojection error in pixels.")] = FUSION.max_reproj,
    max_depth_diff: Annotated[float, typer.Option("--max-depth-diff", help="Largest relative "
                              "depth difference of the round trip.")] = FUSION.max_depth_diff,
    min_views: Annotated[int, typer.Option("--min-views", help="Agreeing neighbours a pixel "
                         "needs (lowered, with a warning, for projects with fewer images).")
                         ] = FUSION.min_views,
    num_neighbours: NeighboursOpt = FUSION.num_neighbours,
    voxel: Annotated[float | None, typer.Option("--voxel", help="Voxel size (scene units) to "
                     "downsample the cloud to.")] = FUSION.voxel,
    mask_dir: MaskDirOpt = FUSION.mask_dir,
    filtered_depth: Annotated[bool, typer.Option("--filtered-depth", help="Also write "
                              "RUN/filtered/<name>.pfm (rejected pixels zeroed).")
                              ] = FUSION.filtered_depth,
    preview: Annotated[bool, typer.Option("--preview/--no-preview", help="Render "
                       "RUN/preview/<cloud>.png from the first camera.")] = FUSION.preview,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
    ray: RayOpt = False,
    ray_address: RayAddressOpt = None,
    workers: WorkersOpt = None,
    cpus_per_worker: CpusPerWorkerOpt = RAY.cpus_per_worker,
) -> None:
    """Fuse the depth maps in RUN/depth/ into one coloured point cloud (PLY, as COLMAP's).

    Per image it also writes RUN/masks/<name>.png (the pixels that are in the cloud).
    """
    from aacvp_cli.pipeline import fuse

    config = FusionConfig(min_conf=min_conf, min_texture=min_texture,
                          max_color_diff=max_color_diff, max_image_error=max_image_error,
                          max_reproj=max_reproj,
                          max_depth_diff=max_depth_diff,
                          min_views=min_views, num_neighbours=num_neighbours, voxel=voxel,
                          mask_dir=None if mask_dir is None else str(mask_dir),
                          filtered_depth=filtered_depth, preview=preview)
    run = renamed(run, work, "--run", "--work")
    cluster = ray_options(ray, ray_address, workers, cpus_per_worker, 0.0)
    result = fuse(project, run, config, images=images, cloud=ply, device=device,
                  threads=threads, progress=StageBars(transient=True), cluster=cluster,
                  model=model)
    if not state.quiet:
        console.print(_summary(result), highlight=False, soft_wrap=True)
        if result.preview is not None:
            console.print(f"preview: {escape(str(result.preview))}", highlight=False)


@handle_errors
def mesh_command(
    cloud: Annotated[Path, typer.Argument(help="The fused cloud (.ply with normals).")],
    ply: Annotated[Path | None, typer.Option("--ply", "--out", "-o", help="The mesh .ply to "
                   "write (default: CLOUD_mesh.ply beside the cloud).")] = None,
    depth: Annotated[int, typer.Option("--depth", help="Poisson octree depth (detail; memory "
                     "grows about 4x a level).")] = MESH.depth,
    trim: Annotated[float, typer.Option("--trim", help="Remove the vertices in this lowest "
                    "density quantile (0 keeps all).")] = MESH.trim,
    threads: ThreadsOpt = None,
) -> None:
    """Screened Poisson surface of a fused cloud (open3d), trimmed by point density."""
    from aacvp_cli.pipeline import mesh

    result = mesh(cloud, ply, MeshConfig(depth=depth, trim=trim), threads)
    if not state.quiet:
        console.print(f"[bold]{escape(str(result.path))}[/bold]: {result.vertices:,} vertices, "
                      f"{result.triangles:,} triangles ({result.removed:,} low-density "
                      "vertices trimmed)", highlight=False)


def register(app: typer.Typer) -> None:
    """Add the ``fuse`` and ``mesh`` commands to ``app``."""
    app.command("fuse")(fuse_command)
    app.command("mesh")(mesh_command)
