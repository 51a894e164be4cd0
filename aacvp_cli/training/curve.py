"""The training curve as a PNG (drawn with OpenCV; no plotting library needed)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np

from aacvp_cli.io.atomic import atomic_write_bytes


def read_log(path: Path) -> tuple[np.ndarray, ...]:
    """(train iterations, train loss, val iterations, val AbsRel, val loss) from
    ``train_log.csv``."""
    train_it, train_loss, val_it, val_rel, val_loss = [], [], [], [], []
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            if row["kind"] == "train" and np.isfinite(float(row["loss"])):  # skipped steps
                train_it.append(int(row["iteration"]))
                train_loss.append(float(row["loss"]))
            elif row["kind"] == "val" and row["abs_rel"]:
                val_it.append(int(row["iteration"]))
                val_rel.append(float(row["abs_rel"]))
                val_loss.append(float(row["loss"]))
    return tuple(np.asarray(a, dtype=np.float64)
                 for a in (train_it, train_loss, val_it, val_rel, val_loss))


def _smooth(values: np.ndarray, window: int = 50) -> np.ndarray:
    if len(values) < window:
        return values
    kernel = np.ones(window) / window
    return np.convolve(values, kernel, mode="valid")


def _panel(x: np.ndarray, y: np.ndarray, title: str, colour, size=(640, 360)) -> np.ndarray:
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 30, 40
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    if len(x) < 2:
        return img
    ly = np.log10(np.maximum(y, 1e-6))
    lo, hi = ly.min(), max(ly.max(), ly.min() + 1e-3)
    px = left + (x - x.min()) / max(np.ptp(x), 1) * (w - left - right)
    py = h - bottom - (ly - lo) / (hi - lo) * (h - top - bottom)
    pts = np.stack([px, py], 1).astype(np.int32)
    cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
    for value, yy in ((10**hi, top + 10), (10**lo, h - bottom)):
        cv2.putText(img, f"{value:.3g}", (5, int(yy)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, f"iteration {int(x.min())} .. {int(x.max())} (log y)", (left, h - 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def plot_curve(log_path: Path, png_path: Path) -> Path:
    """Train loss (running mean), validation loss (what ``best.pt`` follows) and validation
    AbsRel, side by side."""
    train_it, train_loss, val_it, val_rel, val_loss = read_log(log_path)
    smooth = _smooth(train_loss)
    panels = [
        _panel(train_it[len(train_it) - len(smooth):], smooth, "train loss (running mean)",
               (200, 80, 0)),
        _panel(val_it, val_loss, "validation loss (held-out synthetic)", (0, 120, 0)),
        _panel(val_it, val_rel, "validation AbsRel (held-out synthetic)", (0, 0, 200)),
    ]
    ok, data = cv2.imencode(".png", np.concatenate(panels, axis=1))
    atomic_write_bytes(png_path, data.tobytes())
    return png_path
