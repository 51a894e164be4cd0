"""``aacvp synth``: procedural scenes with exact ground-truth depth, as COLMAP projects.

Importing this module stays cheap: the generator (open3d) is imported when the command runs.
"""

from __future__ import annotations

import logging
import re
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import make_progress
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.errors import InputError

log = logging.getLogger("aacvp_cli.cli.synth")

MIN_SIDE, MAX_SIDE = 16, 8192
IMAGE_FORMATS = ("png", "jpg")
DEPTH_FORMATS = ("pfm", "png16")
FAMILIES = ("clutter", "object")  # data.synthetic.FAMILIES, without importing open3d


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``; anything else raises InputError."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if match is None or not all(MIN_SIDE <= int(v) <= MAX_SIDE for v in match.groups()):
        raise InputError(
            f"--size must be WIDTHxHEIGHT with sides from {MIN_SIDE} to {MAX_SIDE} pixels, "
            f"e.g. 640x480 (got '{text}')."
        )
    return int(match.group(1)), int(match.group(2))


def _check(scenes: int, views: int, supersample: int, jobs: int) -> None:
    if scenes < 1:
        raise InputError(f"--scenes must be at least 1 (got {scenes}).")
    if views < 2:
        raise InputError(
            f"--views must be at least 2, MVS needs a reference and a source (got {views})."
        )
    if not 1 <= supersample <= 4:
        raise InputError(f"--supersample must be from 1 to 4 (got {supersample}).")
    if jobs < 1:
        raise InputError(f"--jobs must be at least 1 (got {jobs}).")


def _check_formats(image_format: str, depth_format: str) -> None:
    if image_format not in IMAGE_FORMATS:
        raise InputError(f"--image-format must be png or jpg (got '{image_format}').")
    if depth_format not in DEPTH_FORMATS:
        raise InputError(f"--depth-format must be pfm or png16 (got '{depth_format}').")


def _prepare(out: Path) -> Path:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder; pass a folder for the scenes.")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"Cannot create the output folder {out}: {exc.strerror}.") from exc
    return out


def register(app: typer.Typer) -> None:
    """Add the ``synth`` command to ``app``."""

    @app.command("synth")
    @handle_errors
    def synth(
        out: Annotated[Path, typer.Argument(help="Folder for the scenes (OUT/scene_0000, ...).")],
        scenes: Annotated[int, typer.Option("--scenes", "-n", help="Number of scenes.")] = 1,
        views: Annotated[int, typer.Option("--views", help="Views per scene.")] = 8,
        size: Annotated[str, typer.Option("--size", help="Image size WIDTHxHEIGHT.")] = "160x128",
        seed: Annotated[int, typer.Option("--seed", help="Seed of the first scene (+1 each).")] = 0,
        supersample: Annotated[
            int, typer.Option("--supersample", help="Colour rays per pixel side (anti-aliasing).")
        ] = 2,
        jobs: Annotated[int, typer.Option("--jobs", "-j", help="Parallel worker processes.")] = 1,
        image_format: Annotated[
            str, typer.Option("--image-format", help="png (lossless) or jpg (quality 95).")
        ] = "png",
        depth_format: Annotated[
            str,
            typer.Option("--depth-format", help="pfm (float32) or png16 (16-bit PNG + scale)."),
        ] = "pfm",
        family: Annotated[
            str, typer.Option("--family", help="clutter (a room full of objects, wide lenses) "
                              "or object (one object on black, long lenses on a ring).")
        ] = "clutter",
    ) -> None:
        """Generate synthetic scenes with exact depth: images/, sparse/0/, gt_depth/ each.

        Scene k uses seed SEED+k; finished scenes (with synth.json) are kept, so reruns resume.
        """
        width, height = parse_size(size)
        _check(scenes, views, supersample, jobs)
        _check_formats(image_format, depth_format)
        if family not in FAMILIES:
            raise InputError(f"--family must be clutter or object (got '{family}').")
        root = _prepare(out)
        settings = (views, (width, height), supersample, image_format, depth_format, family)
        args = _pending(root, scenes, seed, settings)
        with make_progress() as progress:
            task = progress.add_task("synth", total=len(args), status="")
            for path in _generate(args, jobs):
                progress.update(task, advance=1, status=path.name)
        log.info(
            "Wrote %d scenes of %d views at %dx%d to %s.", len(args), views, width, height, root
        )


def _pending(root: Path, scenes: int, seed: int, settings: tuple) -> list[tuple]:
    """``make_project`` arguments of the scenes that have no ``synth.json`` yet."""
    todo = [k for k in range(scenes) if not (root / f"scene_{k:04d}" / "synth.json").is_file()]
    if len(todo) < scenes:
        log.info("%d of %d scenes already exist; generating the rest.", scenes - len(todo), scenes)
    return [(seed + k, root / f"scene_{k:04d}", *settings) for k in todo]


def _run(args) -> Path:
    from aacvp_cli.data.synthetic import make_project

    return make_project(*args)


def _generate(args: list[tuple], jobs: int):
    """Yield each written scene folder, in order; ``jobs`` > 1 uses worker processes."""
    if jobs == 1 or len(args) <= 1:
        yield from map(_run, args)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        yield from pool.map(_run, args)
