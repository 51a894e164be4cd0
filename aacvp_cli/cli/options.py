"""Option aliases shared by several commands, so every command spells them the same way."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.distributed.ray_depth import RayOptions
from aacvp_cli.errors import InputError

ProjectArg = Annotated[
    Path,
    typer.Argument(
        help="COLMAP project folder (with sparse/0, sparse/, a model folder or a dense workspace).",
        show_default=True,
    ),
]
ImagesOpt = Annotated[
    Path | None,
    typer.Option("--images", help="Folder of the images (default: PROJECT/images)."),
]
ModelOpt = Annotated[
    int | None,
    typer.Option("--model", min=0, help="Which model of sparse/ (sparse/N); default: the one "
                 "with the most registered images."),
]
#: The run folder, one name in every command (``--out`` stays an alias where it always named
#: the folder: views, depth, reconstruct, adapt).
OutOpt = Annotated[
    Path | None,
    typer.Option("--run", "--out", "-o", help="Run folder (default: PROJECT/aacvp)."),
]
RefOpt = Annotated[
    str | None,
    typer.Option("--ref", help="Reference image: COLMAP image id or file name."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON to stdout.")]
DeviceOpt = Annotated[
    str, typer.Option("--device", help="auto, cpu, cuda or mps (auto: the GPU if there is one).")
]
ThreadsOpt = Annotated[
    int | None, typer.Option("--threads", help="CPU threads for torch (default: all cores).")
]
DepthRangeOpt = Annotated[
    tuple[float, float] | None,
    typer.Option("--depth-range", help="Override the depth range of every reference: MIN MAX."),
]
PhotometricOpt = Annotated[float, typer.Option(
    "--photometric", min=0.0, help="Weight of the photometric loss (SSIM + L1 of the warped "
    "sources, with edge-aware smoothness) on real images; 0: their sparse points only.")]
PlanesOpt = Annotated[str | None, typer.Option(
    "--planes", metavar="COARSE,RESIDUAL", help="Depth hypotheses of the coarsest level and of "
    "every finer one (default 48,8; fewer is faster, see the README's speed section).")]
RefineOpt = Annotated[int | None, typer.Option(
    "--refine", help="Extra residual passes at the finest level, each around the "
    "previous pass's depth (default 0).")]
PixelIntervalOpt = Annotated[float | None, typer.Option(
    "--pixel-interval", help="Spacing of the residual planes in pixels of epipolar "
    "motion (default 1, as trained).")]
CoarseWindowOpt = Annotated[int | None, typer.Option(
    "--coarse-window", help="Read the coarsest level's depth over this many planes either side "
    "of its most probable one (default 0: the expectation over all planes, as the paper).")]
FarPlanesOpt = Annotated[float | None, typer.Option(
    "--far-planes", help="Let the coarse planes reach this many plane spacings beyond the far "
    "end of each depth range (at most 5x it; default 2; 0: they end there).")]
PlaneMotionOpt = Annotated[float | None, typer.Option(
    "--plane-motion", metavar="PIXELS", help="Add coarse planes (up to 192) to a view whose "
    "sources would see a pixel move more than this many coarse-level pixels from plane to "
    "plane: wide baselines (default 0: always the --planes count).")]
PhotometricRefineOpt = Annotated[bool | None, typer.Option(
    "--photometric/--no-photometric", help="After the network, move each depth to where the "
    "reference and its two best sources match best (NCC over 11 x 11 pixels, within 3 pixels "
    "of epipolar motion), where the match is clear (default on; off in the fast preset).",
    show_default=False)]
NumSrcOpt = Annotated[int | None, typer.Option(
    "--num-src", help="Source views per reference (default 4, or the preset's).")]
WeightsOpt = Annotated[
    Path | None,
    typer.Option("--weights", help="Network checkpoint (default: the shipped aacvp_synthetic.pt)."),
]
PresetOpt = Annotated[
    str, typer.Option("--preset", help="fast, default or quality; explicit options override it.")
]
MaxSizeOpt = Annotated[
    int | None,
    typer.Option("--max-size", help="Longest image side used, in pixels (images are scaled with "
                 "K, never cropped; default 1600)."),
]
LevelsOpt = Annotated[
    str, typer.Option("--levels", help="Pyramid levels above the finest, or auto (coarsest "
                      "level 64-128 px on its short side).")
]
TileOpt = Annotated[
    str, typer.Option("--tile", help="Tile side in pixels at every level larger than it, or auto "
                      "(tiles only where a level's cost volume exceeds the memory budget).")
]
MaxMemoryOpt = Annotated[
    float | None,
    typer.Option("--max-memory", help="Memory budget in GB for cost volumes and the feature "
                 "cache (default 2 on the CPU, 60% of the free GPU memory on CUDA)."),
]
PrecisionOpt = Annotated[
    str | None,
    typer.Option("--precision", help="auto, bf16 or fp32 (auto: bf16 where the device runs it "
                 "natively)."),
]
DepthPosesOpt = Annotated[str | None, typer.Option(
    "--refine-poses", help="auto, on or off as in reconstruct (default: what the run folder "
    "already uses, so that its depth maps share their poses; auto in a new run folder).",
    show_default=False)]
RefinePosesOpt = Annotated[str, typer.Option(
    "--refine-poses", help="Bundle-adjust poses (intrinsics fixed, units kept) into the run "
    "folder before the depth stage: auto (the images whose sparse points reproject at 1 px or "
    "more, as SLAM and tracker poses do; kept where it at least halves their error), on "
    "(every pose), off. depth, fuse, adapt and eval sparse on the run folder then use the "
    "same poses.")]
OverwriteOpt = Annotated[
    bool, typer.Option("--overwrite", help="Recompute outputs that already exist and match.")
]
RunOpt = Annotated[
    Path | None,
    typer.Option("--run", help="Run folder with depth/ and confidence/ (default: PROJECT/aacvp)."),
]
#: Old spelling of --run in fuse and export (kept, with a deprecation line).
WorkOpt = Annotated[Path | None, typer.Option("--work", hidden=True)]
#: The cloud (or mesh) file: ``--ply``, with ``--out`` kept as its alias (``aacvp fuse --out
#: scene.ply`` is how the tool has always been shown).
PlyOpt = Annotated[
    Path | None,
    typer.Option("--ply", "--out", "-o", help="The .ply file to write (default: RUN/scene.ply)."),
]


def renamed(new: Path | None, old: Path | None, new_name: str, old_name: str) -> Path | None:
    """The value of an option that ``old_name`` used to spell: says so once on stderr when the
    old spelling is used; ``InputError`` when both are given."""
    from aacvp_cli.errors import InputError

    if old is None:
        return new
    if new is not None:
        raise InputError(f"Pass {new_name} only ({old_name} is its old name).")
    from aacvp_cli.cli.console import console

    console.print(f"[yellow]deprecated[/yellow]: {old_name} is now {new_name}; {old_name} "
                  "will go in a later release.", highlight=False)
    return old


#: The defaults of the Ray options (the CLI never restates them).
RAY = RayOptions()
RayOpt = Annotated[bool, typer.Option(
    "--ray", help="Run on Ray workers (a local Ray, or --ray-address); needs "
    "pip install 'aacvp[ray]'.")]
RayAddressOpt = Annotated[str | None, typer.Option(
    "--ray-address", help="Join this Ray cluster (auto or ray://host:port) instead of starting "
    "a local one; implies --ray.")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", min=1, help="Ray workers (default: the cluster's CPUs / --cpus-per-worker, or "
    "its GPUs / --gpus-per-worker).")]
CpusPerWorkerOpt = Annotated[float, typer.Option(
    "--cpus-per-worker", min=0.01, help="CPUs (and torch threads) of each Ray worker.")]
GpusPerWorkerOpt = Annotated[float, typer.Option(
    "--gpus-per-worker", min=0.0, help="GPUs of each Ray worker (0: CPU workers).")]


def ray_options(ray: bool, address: str | None, workers: int | None, cpus: float,
                gpus: float):
    """``RayOptions`` of the --ray flags (None without --ray / --ray-address); checks that Ray
    is installed first, so a missing extra is one line."""
    if not ray and address is None:
        return None
    from aacvp_cli.distributed.ray_depth import require_ray

    require_ray()
    return RayOptions(address, workers, cpus, gpus)


def parse_planes(value: str) -> dict[str, int]:
    """``"48,8"`` -> the DepthConfig fields; InputError naming the option otherwise."""
    parts = [p.strip() for p in value.split(",")]
    if len(parts) != 2 or not all(p.isdigit() for p in parts) or int(parts[0]) < 2 \
            or int(parts[1]) < 2:
        raise InputError(f"--planes takes COARSE,RESIDUAL, two whole numbers of at least 2 "
                         f"(e.g. 48,8), not {value!r}.")
    return {"coarse_planes": int(parts[0]), "residual_planes": int(parts[1])}
