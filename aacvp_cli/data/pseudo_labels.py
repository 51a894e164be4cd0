"""Training scenes from real COLMAP projects with pseudo-labels: the network's own fused depth.

Self-training (issue "Learning from photographs"): run ``aacvp reconstruct PROJECT --no-fuse``
and ``aacvp fuse PROJECT --filtered-depth`` at full resolution, then train on the project with
``RUN/filtered/<name>.pfm`` as dense targets. The filtered maps keep only pixels that the
geometric check of fusion accepted (consistent with several neighbours); rejected pixels are 0
and not supervised. Training crops are at a fraction of the full resolution, so a label from
full-size inference is finer than what the network resolves at the crop's scale.

The images, cameras, views and ranges come from ``sparse_projects.sparse_project_arrays`` (the
undistorted images of the run folder, so labels and images are the same pixels); ``depths``
holds the resized pseudo-labels instead of the sparse points and ``sparse_depth`` is False, so
the loss treats them as dense ground truth (2 x 2 blocks that agree, ``training.losses``).

Convention: COLMAP pixel centres; a label map of any size is resized to the image by the nearest
pixel centre (``u_label = (u + 0.5) * W_label / W - 0.5``, rounded).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.geometry.camera import resize_nearest
from aacvp_cli.io.atomic import atomic_open
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import read_pfm

#: A view is a training reference only when this share of its pixels carries a label.
MIN_LABELLED_SHARE = 0.05


def _require_labels(run_dir: Path, project: Path | None = None) -> None:
    """``InputError`` unless ``run_dir`` holds fused, filtered depth maps."""
    if not OutputLayout(Path(run_dir)).filtered_dir.is_dir():
        raise InputError(f"{run_dir} has no filtered/ depth maps: run `aacvp fuse "
                         f"{project or 'PROJECT'} --run {run_dir} --filtered-depth` first.")


def with_pseudo_labels(arrays: dict, run_dir: Path,
                       min_share: float = MIN_LABELLED_SHARE) -> dict:
    """``arrays`` (of ``sparse_project_arrays``, made with ``run_dir=run_dir``) with ``depths``
    replaced by ``run_dir/filtered/<name>.pfm`` resized to the images, ``sparse_depth`` False
    and ``references`` the views with at least ``min_share`` labelled pixels (a view without a
    label file stays a source). Other entries (``held_out_depths``) are kept as they are.
    ``InputError`` when the run holds no filtered depth or no view has enough labels.
    """
    _require_labels(run_dir)
    layout = OutputLayout(Path(run_dir))
    height, width = arrays["images"].shape[1:3]
    depths, used = [], []
    for name in arrays["names"]:
        path = layout.filtered_depth(str(name))
        if not path.is_file():
            depths.append(np.zeros((height, width), np.float32)), used.append(False)
            continue
        label = resize_nearest(np.nan_to_num(read_pfm(path)).clip(min=0), width, height)
        depths.append(label)
        used.append(float((label > 0).mean()) >= min_share)
    if not any(used):
        raise InputError(f"{run_dir}/filtered: no view has {min_share:.0%} of its pixels "
                         "labelled; fuse with looser settings or check the run.")
    return {**arrays, "depths": np.stack(depths), "sparse_depth": np.array(False),
            "references": np.flatnonzero(used).astype(np.int64)}


def pseudo_label_arrays(project: Path, run_dir: Path, cache: Path, size: tuple[int, int],
                        min_share: float = MIN_LABELLED_SHARE) -> dict:
    """The cache arrays of ``project`` supervised by ``run_dir/filtered/<name>.pfm`` (see
    :func:`with_pseudo_labels`); ``size``: (W, H) of the training samples."""
    from aacvp_cli.data.sparse_projects import sparse_project_arrays

    _require_labels(run_dir, project)  # before the slow conversion
    return with_pseudo_labels(sparse_project_arrays(project, cache, size, run_dir=run_dir),
                              run_dir, min_share)


def pseudo_label_cache_path(cache: Path, project: Path) -> Path:
    """Where :func:`pseudo_project_to_cache` writes ``project``'s scene file."""
    return Path(cache) / f"pseudo_{Path(project).resolve().name}.npz"


def pseudo_project_to_cache(project: Path, run_dir: Path, cache: Path,
                            size: tuple[int, int]) -> Path:
    """Convert ``project`` with its pseudo-labels once into ``cache/pseudo_<name>.npz``
    (reused when present: delete it after relabelling)."""
    path = pseudo_label_cache_path(cache, project)
    if path.exists():
        return path
    arrays = pseudo_label_arrays(project, run_dir, cache, size)
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path
