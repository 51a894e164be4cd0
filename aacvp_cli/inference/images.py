"""Images as the network sees them: scaled to ``max_size`` with their intrinsics, padded grid.

Convention: COLMAP pixels. Resizing the whole image from ``W x H`` to ``w x h`` maps pixel
centres exactly when ``K`` rows 0 and 1 are scaled by ``w / W`` and ``h / H`` (``cv2.resize``
samples the source at ``(x + 0.5) / s - 0.5``), so nothing is ever cropped.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from aacvp_cli.geometry.camera import scale_intrinsics
from aacvp_cli.io.images import read_image_rgb
from aacvp_cli.io.views_json import ProcessedGrid
from aacvp_cli.scene.model import View

#: The coarsest pyramid level gets at least this many pixels on its short side (auto levels).
COARSEST_MIN_SIDE = 64
MAX_LEVELS = 6


def processed_size(view: View, max_size: int) -> ProcessedGrid:
    """The size used for ``view``: longest side at most ``max_size``, never enlarged.

    Convention: pixel-centre; ``K`` scaled by ``(w / W, h / H)``.
    """
    factor = min(1.0, max_size / max(view.width, view.height))
    width = max(1, round(view.width * factor))
    height = max(1, round(view.height * factor))
    sx, sy = width / view.width, height / view.height
    return ProcessedGrid(width, height, scale_intrinsics(view.K, sx, sy), sx)


def auto_levels(short_side: int, min_side: int = COARSEST_MIN_SIDE) -> int:
    """Levels above the finest so that the coarsest short side is ``min_side`` to ``2 * min_side``
    pixels (0 for images smaller than that)."""
    if short_side < 2 * min_side:
        return 0
    return min(MAX_LEVELS, int(math.floor(math.log2(short_side / min_side))))


def load_processed_image(view: View, size: ProcessedGrid) -> np.ndarray:
    """``(h, w, 3)`` float32 RGB in [0, 1] of ``view`` resized to ``size``.

    Raises ``InputError`` naming the file when it is missing, corrupt or of the wrong size.
    Convention: pixel-centre resizing (``cv2.resize``; area averaging when shrinking).
    """
    rgb = read_image_rgb(view.path, expected_size=(view.width, view.height))
    if (size.width, size.height) != (view.width, view.height):
        shrinking = size.width < view.width
        interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (size.width, size.height), interpolation=interpolation)
    return rgb.astype(np.float32) / 255.0


def grey_levels(image: np.ndarray) -> np.ndarray:
    """``(h, w)`` float32 grey levels in [0, 1] of an ``(h, w, 3)`` RGB image in [0, 1]."""
    return cv2.cvtColor(np.ascontiguousarray(image, dtype=np.float32), cv2.COLOR_RGB2GRAY)
