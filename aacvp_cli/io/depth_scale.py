"""``depth_scale.json``: metres per unit of the 16-bit PNG depth maps in its folder.

Written beside ground-truth PNG depth (``aacvp synth --depth-format png16``); read by the
evaluation, the training converters and the synthetic loaders (the one reader).
"""

from __future__ import annotations

import json
from pathlib import Path

from aacvp_cli.errors import InputError
from aacvp_cli.io.atomic import atomic_write_text

SCALE_FILE = "depth_scale.json"


def write_depth_scale(folder: Path, meta: dict) -> Path:
    """Write ``meta`` (with ``scale``, metres per PNG unit) as the folder's scale file."""
    path = Path(folder) / SCALE_FILE
    atomic_write_text(path, json.dumps(meta, indent=2) + "\n")
    return path


def read_depth_scale(folder: Path) -> float | None:
    """Metres per PNG unit from the folder's scale file; None when there is none,
    ``InputError`` when it is unreadable."""
    path = Path(folder) / SCALE_FILE
    if not path.is_file():
        return None
    try:
        return float(json.loads(path.read_text())["scale"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"Cannot read the depth scale in {path} ({exc}).") from None
