"""Per-reference outputs (depth, confidence, preview), their completeness, and what goes into
``run.json``'s header (config hash, versions); the file itself is :mod:`aacvp_cli.io.run_json`'s.

A rerun skips a reference whose outputs exist, read back complete and carry the current hash.
"""

from __future__ import annotations

import hashlib
import json
import logging
import platform
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from aacvp_cli import __version__
from aacvp_cli.errors import AacvpError
from aacvp_cli.inference.predict import DepthPrediction
from aacvp_cli.inference.preview import write_preview
from aacvp_cli.io.atomic import atomic_write_bytes
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import read_pfm, write_pfm
from aacvp_cli.io.run_json import RunRecord

log = logging.getLogger(__name__)

__all__ = ["RunRecord", "config_hash", "copy_outputs", "output_paths", "outputs_complete",
           "versions", "write_outputs"]


def write_outputs(layout: OutputLayout, name: str, prediction: DepthPrediction,
                  depth_range: tuple[float, float]) -> list[Path]:
    """Write depth, confidence and preview of ``name`` atomically; returns the paths.

    The depth map is written last, so a depth file on disk means the others are there too.
    """
    paths = output_paths(layout, name)
    write_pfm(paths[0], prediction.confidence)
    write_preview(paths[1], prediction.depth, prediction.confidence, depth_range, name)
    write_pfm(paths[2], prediction.depth)
    return paths


def output_paths(layout: OutputLayout, name: str) -> list[Path]:
    """Confidence, preview and depth of ``name``: the order they are written in (depth last)."""
    return [layout.confidence(name), layout.preview(name), layout.depth(name)]


def copy_outputs(source: OutputLayout, target: OutputLayout, name: str) -> list[Path]:
    """Copy the outputs of ``name`` from ``source`` to ``target``, each atomically and in
    :func:`output_paths`' order (depth last, as :func:`write_outputs`); returns their paths."""
    paths = output_paths(target, name)
    for src, dst in zip(output_paths(source, name), paths, strict=True):
        atomic_write_bytes(dst, src.read_bytes())
    return paths


def outputs_complete(layout: OutputLayout, name: str, size: tuple[int, int]) -> bool:
    """Whether the outputs of ``name`` exist and read back whole at ``size`` = (w, h)."""
    try:
        for path in (layout.depth(name), layout.confidence(name)):
            data = read_pfm(path)
            if data.shape != (size[1], size[0]) or not np.all(np.isfinite(data)):
                return False
        preview = layout.preview(name)
        return preview.is_file() and cv2.imread(str(preview), cv2.IMREAD_UNCHANGED) is not None
    except (AacvpError, OSError, ValueError):
        return False


def config_hash(fields: dict[str, Any]) -> str:
    """Short sha256 of the canonical JSON of ``fields``."""
    text = json.dumps(fields, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def versions() -> dict[str, str]:
    """Versions of aacvp, Python, torch and the libraries that shape the results."""
    import pycolmap
    import torch

    return {"aacvp": __version__, "python": platform.python_version(),
            "torch": torch.__version__, "numpy": np.__version__, "opencv": cv2.__version__,
            "pycolmap": getattr(pycolmap, "__version__", "unknown"),
            "platform": platform.platform()}
