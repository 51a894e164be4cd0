"""The step of ``aacvp train``: the real data added to the cache, the training, its curve.

Importing this module stays cheap: torch, the converters and the trainer are imported when
:func:`run_training` runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path

from aacvp_cli.errors import InputError
from aacvp_cli.training.config import TrainConfig


@dataclass(frozen=True)
class RealData:
    """Real data trained on beside the synthetic scenes (converted into the cache once).

    projects: COLMAP projects, supervised by their sparse points; or exactly one project with
    ``gt_depth``, its ground-truth depth folder (PFM or 16-bit PNG in ``gt_scale`` units per
    metre; None: ``depth_scale.json``), then sampled like a synthetic scene; mvsnet: an
    MVSNet/DTU/BlendedMVS scan (with ``pair.txt``) or a folder of them. ``pseudo_labels``: one
    run folder per project (same order) whose ``filtered/`` depth (``aacvp fuse
    --filtered-depth``) supervises that project densely instead of its sparse points.
    """

    projects: tuple[Path, ...] = ()
    pseudo_labels: tuple[Path, ...] = ()
    gt_depth: Path | None = None
    gt_scale: float | None = None
    mvsnet: Path | None = None


@dataclass
class TrainResult:
    """What :func:`run_training` wrote: the best checkpoint and the loss curve (PNG)."""

    best: Path
    curve: Path


def add_real_data(cache: Path, size: tuple[int, int], data: RealData,
                  status: Callable[[str], AbstractContextManager] | None = None,
                  on_note: Callable[[str], None] | None = None) -> None:
    """Convert ``data`` into the training cache ``cache`` at ``size`` (once).

    ``status(text)`` is held around each slow conversion; ``on_note(text)`` gets one line per
    source added. ``InputError`` for a ``gt_depth`` without exactly one project, pseudo-label
    runs that do not pair with the projects, or an ``mvsnet`` path that holds no scan.
    """
    from aacvp_cli.data.project_arrays import colmap_project_to_cache, mvsnet_scan_to_cache
    from aacvp_cli.data.pseudo_labels import pseudo_project_to_cache
    from aacvp_cli.data.sparse_projects import sparse_project_to_cache
    from aacvp_cli.training.train import real_cache

    note = on_note or (lambda text: None)
    projects = list(data.projects)
    if data.gt_depth is not None:
        if len(projects) != 1:
            raise InputError("--gt-depth goes with exactly one --project.")
        path = colmap_project_to_cache(projects[0], data.gt_depth, cache, size, data.gt_scale)
        note(f"training also on {projects[0]} ({path.name})")
        projects = []
    labels = list(data.pseudo_labels)
    if labels and (len(labels) != len(projects) or data.gt_depth is not None):
        raise InputError(f"--pseudo-labels pairs with --project: {len(labels)} runs for "
                         f"{len(projects)} projects.")
    for n, project in enumerate(projects):
        if labels:
            with nullcontext() if status is None else status(
                    f"reading the pseudo-labels of {project} from {labels[n]}"):
                path = pseudo_project_to_cache(project, labels[n], real_cache(cache), size)
            note(f"training also on {project}, supervised by the fused depth of {labels[n]} "
                 f"({path.name})")
            continue
        with nullcontext() if status is None else status(
                f"reading the sparse points of {project}"):
            path = sparse_project_to_cache(project, real_cache(cache), size)
        note(f"training also on {project}, supervised by its sparse points ({path.name})")
    mvsnet = data.mvsnet
    if mvsnet is not None:
        if not mvsnet.is_dir():
            raise InputError(f"--mvsnet {mvsnet} is not a folder.")
        scans = [mvsnet] if (mvsnet / "pair.txt").is_file() else sorted(
            p for p in mvsnet.iterdir() if (p / "pair.txt").is_file())
        if not scans:
            raise InputError(f"{mvsnet} holds no scan with a pair.txt (MVSNet layout).")
        for scan in scans:
            mvsnet_scan_to_cache(scan, cache, size)
        note(f"training also on {len(scans)} MVSNet-layout scans from {mvsnet}")


def run_training(
    config: TrainConfig,
    data: RealData | None = None,
    resume: bool = False,
    threads: int | None = None,
    *,
    progress: Callable[[str], AbstractContextManager[Callable[[dict], None] | None]]
    | None = None,
    status: Callable[[str], AbstractContextManager] | None = None,
    on_note: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train (or with ``resume`` continue) as ``config`` says, on the synthetic scenes and
    ``data``; then draw ``OUT/loss_curve.png`` from ``OUT/train_log.csv``.

    ``config.device`` may be ``auto`` (as ``resolve_device``: CUDA, else MPS, else CPU);
    ``threads``: torch CPU threads (None or 0: torch's default). ``InputError`` when
    ``config.init_weights`` is not a file, the device is unavailable or ``data`` is unusable
    (:func:`add_real_data`, whose ``status`` and ``on_note`` these are).
    ``progress("training")`` is held while training and yields ``on_step(info)`` (see
    ``training.train.train``).
    """
    import torch

    from aacvp_cli.inference.engine import resolve_device
    from aacvp_cli.training.curve import plot_curve
    from aacvp_cli.training.train import train

    # the rule of every command: auto is CUDA, else MPS, else CPU; an unavailable explicit
    # device is an InputError here, not a traceback from the first step
    config = dataclasses.replace(config, device=str(resolve_device(config.device)))
    if threads:
        torch.set_num_threads(threads)
    init = config.init_weights
    if init is not None and not Path(init).is_file():
        raise InputError(f"--init {init} is not a file.")
    add_real_data(Path(config.cache_dir), config.size, data or RealData(), status, on_note)
    with nullcontext(None) if progress is None else progress("training") as on_step:
        best = train(config, resume=resume, on_step=on_step)
    out = Path(config.out_dir)
    return TrainResult(best, plot_curve(out / "train_log.csv", out / "loss_curve.png"))
