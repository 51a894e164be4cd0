"""Ground-truth depth files of synthetic projects: exact PFM, or compact 16-bit PNG.

``pfm``: ``gt_depth/<image name>.pfm``, float32 z-depth in metres (exact; 4 bytes a pixel).
``png16``: ``gt_depth/<image name>.png``, uint16 values; ``depth = value * scale`` metres with
the one ``scale`` of ``gt_depth/depth_scale.json`` (the largest depth maps to 65000, so the
step is below 2e-5 of the largest depth); value 0 means no depth. Lossless PNG, much smaller.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.io.atomic import atomic_write_bytes
from aacvp_cli.io.depth_scale import SCALE_FILE, read_depth_scale, write_depth_scale
from aacvp_cli.io.pfm import read_pfm, write_pfm

FORMATS = ("pfm", "png16")
MAX_VALUE = 65000


def write_gt_depths(gt_dir: Path, names: list[str], depths: np.ndarray, fmt: str = "pfm"):
    """Write (V, H, W) float32 depths (metres, 0 = none) for the images ``names``."""
    gt_dir = Path(gt_dir)
    if fmt == "pfm":
        for name, depth in zip(names, depths, strict=True):
            write_pfm(gt_dir / f"{name}.pfm", depth)
        return
    if fmt != "png16":
        raise ValueError(f"unknown depth format {fmt!r}; use one of {FORMATS}")
    scale = float(depths.max()) / MAX_VALUE if depths.max() > 0 else 1.0
    for name, depth in zip(names, depths, strict=True):
        values = np.round(depth.astype(np.float64) / scale)
        values = np.where(depth > 0, np.clip(values, 1, 65535), 0).astype(np.uint16)
        ok, encoded = cv2.imencode(".png", values, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if not ok:
            raise RuntimeError(f"could not encode the depth of {name}")
        atomic_write_bytes(gt_dir / f"{name}.png", encoded.tobytes())
    meta = {"scale": scale, "unit": "metre", "encoding": "depth = value * scale; 0 = no depth"}
    write_depth_scale(gt_dir, meta)


def read_gt_depth(project: Path, name: str) -> np.ndarray:
    """(H, W) float32 ground-truth z-depth in metres of image ``name`` (0 = none).

    Convention: pixel ``(u, v)`` holds the depth at ``(u + 0.5, v + 0.5)`` (COLMAP).
    """
    gt_dir = Path(project) / "gt_depth"
    pfm = gt_dir / f"{name}.pfm"
    if pfm.is_file():
        return read_pfm(pfm)
    png = gt_dir / f"{name}.png"
    if not png.is_file():
        raise InputError(f"No ground-truth depth for {name} in {gt_dir} (.pfm or .png).")
    values = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    if values is None or values.dtype != np.uint16:
        raise InputError(f"{png} is not a 16-bit PNG depth map; regenerate the scene.")
    scale = read_depth_scale(gt_dir)
    if scale is None:
        raise InputError(f"{png} is a 16-bit PNG without {gt_dir / SCALE_FILE}; regenerate "
                         "the scene.")
    return (values.astype(np.float64) * scale).astype(np.float32)
