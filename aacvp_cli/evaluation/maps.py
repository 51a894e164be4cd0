"""Finding, reading and resampling depth maps for evaluation.

A depth folder is any of: an aacvp run folder (``depth/``, ``confidence/``), a folder of PFM
files, a COLMAP dense workspace (``stereo/depth_maps/*.{geometric,photometric}.bin``), or a
ground-truth folder of 16-bit PNGs (``gt_depth/`` with its ``depth_scale.json``, or any PNGs
with ``units_per_metre``). A project folder with ``aacvp/`` or ``gt_depth/`` inside works too.
Maps are keyed by image name: ``depth/cam1/0001.jpg.pfm`` -> ``cam1/0001.jpg``.

Convention: COLMAP pixels (origin at the image corner, pixel centres at ``u + 0.5``); depth 0
or NaN means no depth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.io.colmap_dense import read_depth_map
from aacvp_cli.io.depth_scale import SCALE_FILE, read_depth_scale
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import read_pfm

#: Suffixes of depth files, longest first so ``.geometric.bin`` wins over ``.bin``.
SUFFIXES = (".geometric.bin", ".photometric.bin", ".bin", ".pfm", ".png")
#: File beside 16-bit PNGs that holds their scale (metres per unit), as ``aacvp synth`` writes.
#: Sub-folders searched, in order, for predictions (run, project, COLMAP workspace) ...
PRED_NESTED = ("depth", "aacvp/depth", "stereo/depth_maps", "dense/stereo/depth_maps")
#: ... and for ground truth (a synthetic project).
GT_NESTED = ("gt_depth",)


def split_name(path: Path, root: Path) -> tuple[str, int] | None:
    """``(image name, rank of the suffix)`` of a depth file under ``root``, or None."""
    rel = path.relative_to(root).as_posix()
    for rank, suffix in enumerate(SUFFIXES):
        if rel.lower().endswith(suffix):
            return rel[: -len(suffix)], rank
    return None


def _has_maps(folder: Path) -> bool:
    return any(p.is_file() and split_name(p, folder) is not None for p in folder.rglob("*"))


def depth_folder(path: Path, nested: tuple[str, ...] = PRED_NESTED) -> Path:
    """The folder that holds the depth files of ``path``: the first of ``nested`` inside it
    that holds maps, else ``path`` itself (see the module docstring)."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"The depth folder {path} does not exist; pass a run folder, a folder "
                         "of .pfm/.bin/.png depth maps or a single map.")
    for sub in nested:
        if (path / sub).is_dir() and _has_maps(path / sub):
            return path / sub
    if _has_maps(path):
        return path
    raise InputError(f"No depth maps (.pfm, .bin or 16-bit .png) in {path}; pass the run folder "
                     "or the folder that holds them.")


def collect_maps(path: Path, nested: tuple[str, ...] = PRED_NESTED) -> dict[str, Path]:
    """``{image name: file}`` of a depth folder or a single depth file.

    With both ``.geometric.bin`` and ``.photometric.bin`` (COLMAP), the geometric map is used.
    ``previews/`` PNGs and hidden temporary files are skipped.
    """
    path = Path(path)
    if path.is_file():
        found = split_name(path, path.parent)
        if found is None:
            raise InputError(f"{path} is not a depth map (.pfm, .bin or .png).")
        return {found[0]: path}
    root = depth_folder(path, nested)
    best: dict[str, tuple[int, Path]] = {}
    for file in sorted(root.rglob("*")):
        found = split_name(file, root) if file.is_file() else None
        if found is None or file.name.startswith("."):
            continue
        name, rank = found
        if name not in best or rank < best[name][0]:
            best[name] = (rank, file)
    return {name: file for name, (_, file) in sorted(best.items())}


def _png_scale(path: Path, units_per_metre: float | None) -> float:
    """Metres per PNG unit: ``1 / units_per_metre``, else the scale file beside the PNG."""
    if units_per_metre is not None:
        if not units_per_metre > 0:
            raise InputError(f"--gt-scale must be positive (got {units_per_metre}).")
        return 1.0 / float(units_per_metre)
    folders = [path.parent] + [p for p in path.parents if p.name == "gt_depth"][:1]
    for folder in folders:
        scale = read_depth_scale(folder)
        if scale is not None:
            return scale
    raise InputError(f"{path} is a 16-bit PNG without a {SCALE_FILE} beside it; pass "
                     "--gt-scale UNITS_PER_METRE (e.g. 1000 for millimetres).")


def read_png_depth(path: Path, units_per_metre: float | None = None) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit PNG (0 = no depth)."""
    values = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if values is None:
        raise InputError(f"Cannot read the PNG depth map {path}.")
    if values.dtype != np.uint16 or values.ndim != 2:
        raise InputError(f"{path} is not a one-channel 16-bit PNG depth map.")
    return (values.astype(np.float64) * _png_scale(path, units_per_metre)).astype(np.float32)


def read_depth(path: Path, units_per_metre: float | None = None) -> np.ndarray:
    """(H, W) float32 depth of a PFM, COLMAP ``.bin`` or 16-bit PNG; no depth becomes 0."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        depth = read_pfm(path)
    elif suffix == ".bin":
        depth = read_depth_map(path)
    elif suffix == ".png":
        depth = read_png_depth(path, units_per_metre)
    else:
        raise InputError(f"{path} is not a depth map (.pfm, .bin or .png).")
    if depth.ndim != 2:
        raise InputError(f"{path} has {depth.shape[2]} channels; a depth map has one.")
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def run_root(depth_file: Path, name: str) -> Path | None:
    """The run folder of a map ``<run>/depth/<name>.pfm``; None when it is not in a ``depth/``."""
    root = Path(depth_file).parent
    for _ in Path(name).parts[1:]:
        root = root.parent
    return root.parent if root.name == "depth" else None


def confidence_path(depth_file: Path, name: str) -> Path | None:
    """``<run>/confidence/<name>.pfm`` for a map in ``<run>/depth/``; None elsewhere."""
    root = run_root(depth_file, name)
    return None if root is None else OutputLayout(root).confidence(name)


def pixel_map(src_size, dst_size, affine=None) -> tuple[np.ndarray, np.ndarray]:
    """Source column and row of every destination pixel centre (-1 where outside).

    ``affine`` = ``(sx, ox, sy, oy)`` maps destination to source coordinates,
    ``x_src = sx * x_dst + ox``; default a pure resize, ``sx = W_src / W_dst``.
    Sizes are ``(W, H)``. Convention: COLMAP pixels; nearest pixel centre = ``floor(x)``.
    """
    (ws, hs), (wd, hd) = src_size, dst_size
    sx, ox, sy, oy = affine if affine is not None else (ws / wd, 0.0, hs / hd, 0.0)
    cols = np.floor(sx * (np.arange(wd) + 0.5) + ox).astype(np.int64)
    rows = np.floor(sy * (np.arange(hd) + 0.5) + oy).astype(np.int64)
    cols[(cols < 0) | (cols >= ws)] = -1
    rows[(rows < 0) | (rows >= hs)] = -1
    return cols, rows


def resample_nearest(image: np.ndarray, dst_size, affine=None) -> np.ndarray:
    """``image`` (H, W) sampled at the pixel centres of a ``dst_size = (W, H)`` grid.

    Nearest pixel centre, no interpolation (depth edges stay sharp); 0 outside the source.
    Convention: COLMAP pixels (see :func:`pixel_map`).
    """
    height, width = image.shape
    if (width, height) == tuple(dst_size) and affine is None:
        return image
    cols, rows = pixel_map((width, height), dst_size, affine)
    out = image[np.maximum(rows, 0)[:, None], np.maximum(cols, 0)[None, :]]
    out[(rows < 0)[:, None] | (cols < 0)[None, :]] = 0
    return out


def processed_camera(entry) -> tuple[np.ndarray, int, int] | None:
    """``(K, width, height)`` of the grid the depth map of a views.json entry is in, or None.

    (:attr:`ReferenceEntry.processed`; None as well when the entry is malformed: the
    evaluation then falls back to the image's own camera).
    """
    try:
        grid = entry.processed if entry is not None else None
    except ValueError:
        return None
    return None if grid is None else (grid.K, grid.width, grid.height)


def scaled_K(K: np.ndarray, size, new_size) -> np.ndarray:
    """``K`` of an image of ``size = (W, H)`` resized to ``new_size``. Convention: COLMAP."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[0] *= new_size[0] / size[0]
    out[1] *= new_size[1] / size[1]
    return out
