"""Pictures for ``aacvp eval cloud --plot``, drawn with OpenCV (no display, no matplotlib).

``histogram.png``: accuracy and completeness distance histograms with the threshold marked.
``error.png``: the predicted cloud coloured by accuracy beside the reference coloured by
completeness (blue = 0, red = ``2 x threshold`` or more), projected orthographically along the
clouds' thinnest principal axis, or through a pinhole camera, with a z-buffer (nearest wins).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.io.atomic import atomic_write_bytes

BINS = 60
PANEL = 640
#: Points drawn per panel at most (a random subset beyond that).
MAX_DRAWN = 3_000_000
BACKGROUND = 255


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    atomic_write_bytes(path, encoded.tobytes())


def _text(image, text, org, scale=0.5, colour=(0, 0, 0)):
    cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _histogram_panel(dist: np.ndarray, top: float, threshold: float, title: str) -> np.ndarray:
    height, width, margin = 300, PANEL, 40
    panel = np.full((height, width, 3), BACKGROUND, np.uint8)
    counts, _ = np.histogram(np.clip(dist, 0, top), bins=BINS, range=(0, top))
    shares = counts / max(len(dist), 1)
    scale = (height - 2 * margin) / max(shares.max(), 1e-12)
    bar = (width - 2 * margin) / BINS
    for k, share in enumerate(shares):
        x0 = int(margin + k * bar)
        cv2.rectangle(panel, (x0, height - margin - int(share * scale)),
                      (int(x0 + bar) - 1, height - margin), (180, 120, 40), -1)
    x_t = int(margin + min(threshold / top, 1.0) * (width - 2 * margin))
    cv2.line(panel, (x_t, margin), (x_t, height - margin), (0, 0, 220), 1)
    cv2.line(panel, (margin, height - margin), (width - margin, height - margin), (0, 0, 0), 1)
    _text(panel, title, (margin, 22))
    _text(panel, "0", (margin - 4, height - margin + 18), 0.4)
    _text(panel, f"{top:.3g} (last bin: more)", (width - margin - 150, height - margin + 18), 0.4)
    _text(panel, f"threshold {threshold:.3g}", (x_t + 4, margin + 12), 0.4, (0, 0, 220))
    _text(panel, f"peak bin {shares.max():.1%} of points", (width - 230, 22), 0.4)
    return panel


def write_histogram(path: Path, accuracy: np.ndarray, completeness: np.ndarray,
                    threshold: float, max_dist: float | None) -> None:
    """Two stacked histograms (accuracy above completeness) over [0, top]."""
    top = max_dist if max_dist is not None else 5.0 * threshold
    image = np.vstack([
        _histogram_panel(accuracy, top, threshold, "accuracy: prediction -> reference"),
        _histogram_panel(completeness, top, threshold, "completeness: reference -> prediction"),
    ])
    _write_png(Path(path), image)


def ortho_axes(xyz: np.ndarray) -> np.ndarray:
    """(3, 3) rows: image x, image y, viewing direction (the thinnest principal axis)."""
    centred = xyz - xyz.mean(axis=0)
    sample = centred[:: max(1, len(centred) // 200_000)]
    _, _, vt = np.linalg.svd(sample, full_matrices=False)
    axes = vt.copy()
    if np.linalg.det(axes) < 0:
        axes[2] *= -1
    return axes


def _ortho_pixels(xyz, axes, low, extent):
    proj = (xyz - low) @ axes.T
    return proj[:, :2] / extent * (PANEL - 1), proj[:, 2]


def splat(uv: np.ndarray, depth: np.ndarray, colours: np.ndarray, size: tuple[int, int],
          radius: int = 1) -> np.ndarray:
    """(H, W, 3) BGR image of points at pixel positions ``uv`` with a z-buffer (nearest wins).

    Each point covers a ``(2 radius + 1)^2`` square. Convention: pixel ``(col, row)`` covers
    ``[col, col + 1) x [row, row + 1)``.
    """
    width, height = size
    image = np.full((height, width, 3), BACKGROUND, np.uint8)
    offsets = [(dx, dy) for dx in range(-radius, radius + 1) for dy in range(-radius, radius + 1)]
    base = np.floor(uv).astype(np.int64)
    cols = np.concatenate([base[:, 0] + dx for dx, _ in offsets])
    rows = np.concatenate([base[:, 1] + dy for _, dy in offsets])
    z = np.tile(depth, len(offsets))
    which = np.tile(np.arange(len(depth)), len(offsets))
    ok = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & (z > 0)
    pixel, z, which = rows[ok] * width + cols[ok], z[ok], which[ok]
    order = np.lexsort((z, pixel))
    first = np.ones(len(order), bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    chosen = order[first]
    image.reshape(-1, 3)[pixel[chosen]] = colours[which[chosen]]
    return image


def error_colours(dist: np.ndarray, top: float) -> np.ndarray:
    """(N, 3) BGR colours: turbo colour map over [0, top]."""
    values = np.clip(dist / top, 0, 1) * 255
    return cv2.applyColorMap(values.astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)[:, 0]


def _subset(xyz, dist, seed=0):
    if len(xyz) <= MAX_DRAWN:
        return xyz, dist
    keep = np.random.default_rng(seed).choice(len(xyz), MAX_DRAWN, replace=False)
    return xyz[keep], dist[keep]


def _panel_ortho(xyz, dist, top, axes, low, extent, size):
    uv, depth = _ortho_pixels(xyz, axes, low, extent)
    return splat(uv, depth + 1.0, error_colours(dist, top), size)


def _panel_camera(xyz, dist, top, camera):
    K, cam_from_world, (width, height) = camera
    scale = PANEL / max(width, height)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    cam = xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ K.T)[:, :2] / cam[:, 2:3] * scale
    uv = np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)
    return splat(uv, cam[:, 2], error_colours(dist, top), size)


def image_camera(project: Path, image: str):
    """``(K, cam_from_world, (W, H))`` of one registered image (name or id) of ``project``, for
    :func:`write_error_image` (distortion ignored)."""
    from aacvp_cli.scene.colmap import read_reconstruction, registered_images, resolve_project

    rec = read_reconstruction(resolve_project(project).model_dir)
    for im in registered_images(rec):
        if im.name == image or str(im.image_id) == image:
            cam = rec.cameras[im.camera_id]
            cam_from_world = np.eye(4)
            cam_from_world[:3, :] = im.cam_from_world().matrix()
            K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
            return K, cam_from_world, (int(cam.width), int(cam.height))
    raise InputError(f"The image '{image}' is not a registered image of {project}; run "
                     "`aacvp views` to list them.")


def write_error_image(path: Path, pred_xyz, accuracy, ref_xyz, completeness, threshold: float,
                      camera=None) -> None:
    """Prediction coloured by accuracy | reference coloured by completeness, with a colour bar.

    ``camera``: ``(K, cam_from_world, (W, H))`` to look through a pinhole camera (COLMAP
    pixels), else orthographic along the thinnest principal axis of both clouds.
    """
    top = 2.0 * threshold
    pred_xyz, accuracy = _subset(pred_xyz, accuracy)
    ref_xyz, completeness = _subset(ref_xyz, completeness, 1)
    if camera is None:
        both = np.vstack([pred_xyz, ref_xyz])
        axes = ortho_axes(both)
        proj = both @ axes.T
        low_p, high_p = proj.min(axis=0), proj.max(axis=0)
        span = np.maximum(high_p - low_p, 1e-12)
        extent = float(span[:2].max())
        size = (max(1, int(round(PANEL * span[0] / extent))),
                max(1, int(round(PANEL * span[1] / extent))))
        low = low_p @ axes  # world point whose projection is the lower corner
        panels = [_panel_ortho(x, d, top, axes, low, extent, size)
                  for x, d in ((pred_xyz, accuracy), (ref_xyz, completeness))]
    else:
        panels = [_panel_camera(x, d, top, camera)
                  for x, d in ((pred_xyz, accuracy), (ref_xyz, completeness))]
    gap = np.full((panels[0].shape[0], 8, 3), 200, np.uint8)
    image = np.hstack([panels[0], gap, panels[1]])
    _write_png(Path(path), np.vstack([_legend(image.shape[1], top), image]))


def _legend(width: int, top: float) -> np.ndarray:
    legend = np.full((44, width, 3), BACKGROUND, np.uint8)
    bar = error_colours(np.linspace(0, top, 256), top)
    strip = cv2.resize(bar[None], (256, 12), interpolation=cv2.INTER_NEAREST)
    legend[26:38, 10:266] = strip
    _text(legend, "left: prediction by accuracy   right: reference by completeness", (10, 18))
    _text(legend, "0", (270, 37), 0.4)
    _text(legend, f"{top:.3g} (2x threshold) or more", (290, 37), 0.4)
    return legend
