"""The step of ``aacvp synth``: procedural scenes written as COLMAP projects, resumable.

Importing this module stays cheap: the generator (open3d) is imported where a scene is made,
in this process or in the worker processes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path

from aacvp_cli.config import SYNTH_FAMILIES, SynthConfig
from aacvp_cli.errors import InputError

log = logging.getLogger(__name__)

IMAGE_FORMATS = ("png", "jpg")
DEPTH_FORMATS = ("pfm", "png16")


@dataclass
class SynthResult:
    """What :func:`synthesize` did: the output folder, the scene folders it wrote (in order)
    and how many scenes were there already (kept as they are)."""

    root: Path
    written: list[Path]
    existing: int


def check_config(config: SynthConfig) -> None:
    """``InputError`` for values no run can use (the size is checked where it is parsed)."""
    if config.scenes < 1:
        raise InputError(f"--scenes must be at least 1 (got {config.scenes}).")
    if config.views < 2:
        raise InputError(
            f"--views must be at least 2, MVS needs a reference and a source (got {config.views})."
        )
    if not 1 <= config.supersample <= 4:
        raise InputError(f"--supersample must be from 1 to 4 (got {config.supersample}).")
    if config.jobs < 1:
        raise InputError(f"--jobs must be at least 1 (got {config.jobs}).")
    if config.image_format not in IMAGE_FORMATS:
        raise InputError(f"--image-format must be png or jpg (got '{config.image_format}').")
    if config.depth_format not in DEPTH_FORMATS:
        raise InputError(f"--depth-format must be pfm or png16 (got '{config.depth_format}').")
    if config.family not in SYNTH_FAMILIES:
        raise InputError(f"--family must be one of {', '.join(SYNTH_FAMILIES)} "
                         f"(got '{config.family}').")


def _prepare(out: Path) -> Path:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder; pass a folder for the scenes.")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"Cannot create the output folder {out}: {exc.strerror}.") from exc
    return out


def _pending(root: Path, config: SynthConfig) -> list[tuple]:
    """``make_project`` arguments of the scenes that have no ``synth.json`` yet."""
    scenes = config.scenes
    todo = [k for k in range(scenes) if not (root / f"scene_{k:04d}" / "synth.json").is_file()]
    if len(todo) < scenes:
        log.info("%d of %d scenes already exist; generating the rest.", scenes - len(todo), scenes)
    settings = (config.views, config.size, config.supersample, config.image_format,
                config.depth_format, config.family)
    return [(config.seed + k, root / f"scene_{k:04d}", *settings) for k in todo]


def _run(args) -> Path:
    from aacvp_cli.data.synthetic import make_project

    return make_project(*args)


def _generate(args: list[tuple], jobs: int) -> Iterator[Path]:
    """Yield each written scene folder, in order; ``jobs`` > 1 uses worker processes."""
    if jobs == 1 or len(args) <= 1:
        yield from map(_run, args)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        yield from pool.map(_run, args)


def synthesize(
    out: Path,
    config: SynthConfig | None = None,
    progress: Callable[[int | None], AbstractContextManager[Callable[[str], None] | None]]
    | None = None,
) -> SynthResult:
    """Generate ``config.scenes`` scenes into ``out/scene_0000``, ... (images/, sparse/0/,
    gt_depth/ and synth.json each); scene ``k`` has the seed ``config.seed + k``.

    Scenes that have a ``synth.json`` are kept, so a rerun resumes; ``config.jobs`` > 1
    generates in that many worker processes. ``progress(total)`` is held while the missing
    scenes are made and yields ``on_scene(folder name)``, called as each one is written.
    """
    config = config or SynthConfig()
    check_config(config)
    root = _prepare(Path(out))
    args = _pending(root, config)
    written = []
    with nullcontext(None) if progress is None else progress(len(args)) as on_scene:
        for path in _generate(args, config.jobs):
            written.append(path)
            if on_scene is not None:
                on_scene(path.name)
    width, height = config.size
    log.info("Wrote %d scenes of %d views at %dx%d to %s.", len(args), config.views, width,
             height, root)
    return SynthResult(root, written, config.scenes - len(args))
