"""``aacvp eval depth``: predicted depth maps against ground truth, per image and pooled.

Every ground-truth image is evaluated; a prediction that is missing counts against
completeness. Predictions of another size are resampled to the ground-truth grid (nearest pixel
centre): through the processed ``K`` of ``views.json`` when the run has one and the ground truth
is the full-size image, else as a pure resize.

Convention: COLMAP pixels (pixel centres at ``u + 0.5``); depths in metres, 0 = none.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.evaluation.maps import (
    GT_NESTED,
    collect_maps,
    confidence_path,
    processed_camera,
    read_depth,
    resample_nearest,
    run_root,
)
from aacvp_cli.evaluation.metrics import DEFAULT_THRESHOLDS, DepthSums, depth_sums
from aacvp_cli.io.layout import OutputLayout

log = logging.getLogger(__name__)


@dataclass
class ImageDepthResult:
    """One ground-truth image: ``status`` is ``ok``, ``missing`` or ``no confidence``."""

    name: str
    status: str
    sums: DepthSums
    pred_size: tuple[int, int] | None = None


@dataclass
class DepthReport:
    """Per-image results, the pooled sums, and names of predictions without ground truth."""

    images: list[ImageDepthResult]
    overall: DepthSums
    unmatched: list[str] = field(default_factory=list)
    min_conf: float | None = None

    def to_dict(self) -> dict:
        def row(item: ImageDepthResult) -> dict:
            return {"name": item.name, "status": item.status, **item.sums.summary()}

        return {
            "thresholds_m": list(self.overall.thresholds),
            "min_conf": self.min_conf,
            "images": [row(item) for item in self.images],
            "overall": self.overall.summary(),
            "missing": [i.name for i in self.images if i.status != "ok"],
            "predictions_without_gt": self.unmatched,
        }


def _views_entries(pred_files: dict[str, Path]) -> dict:
    """``{name: ReferenceEntry}`` from the run's ``views.json`` (empty when there is none)."""
    from aacvp_cli.io.views_json import read_views_json

    name, file = next(iter(pred_files.items()))
    root = run_root(file, name)
    views_json = OutputLayout(root).views_json if root is not None else None
    if views_json is None or not views_json.is_file():
        return {}
    try:
        return {r.name: r for r in read_views_json(views_json).references}
    except InputError as exc:
        log.warning("ignoring %s: %s", views_json, exc)
        return {}


def _affine(entry, pred_shape, gt_shape):
    """Map from ground-truth pixels to prediction pixels through the processed ``K``."""
    camera = processed_camera(entry)
    if camera is None:
        return None
    Kp, width, height = camera
    if pred_shape != (height, width) or gt_shape != (entry.height, entry.width):
        return None
    K = entry.K
    sx, sy = Kp[0, 0] / K[0, 0], Kp[1, 1] / K[1, 1]
    return sx, Kp[0, 2] - sx * K[0, 2], sy, Kp[1, 2] - sy * K[1, 2]


def confident_prediction(file: Path, name: str,
                         min_conf: float | None) -> tuple[np.ndarray | None, str]:
    """``(depth, status)``: the map with 0 where its confidence is below ``min_conf`` (all of
    it when None); ``(None, "no confidence")`` when that map has no confidence file."""
    pred = read_depth(file)
    if min_conf is None:
        return pred, "ok"
    conf_file = confidence_path(file, name)
    if conf_file is None or not conf_file.is_file():
        return None, "no confidence"
    conf = _read_conf(conf_file)
    if conf.shape != pred.shape:
        raise InputError(f"{conf_file} is {conf.shape[1]}x{conf.shape[0]} but its depth map is "
                         f"{pred.shape[1]}x{pred.shape[0]}; rerun the depth step.")
    return np.where(conf >= min_conf, pred, 0.0).astype(np.float32), "ok"


def _read_conf(path: Path) -> np.ndarray:
    from aacvp_cli.io.pfm import read_pfm

    conf = read_pfm(path)
    return np.nan_to_num(conf if conf.ndim == 2 else conf[:, :, 0], nan=0.0)


def check_confidence_folder(pred_files: dict[str, Path], min_conf: float | None) -> None:
    """With ``min_conf``: one sentence when the maps' run folder has no ``confidence/``."""
    if min_conf is None or not pred_files:
        return
    name, file = next(iter(pred_files.items()))
    conf = confidence_path(file, name)
    if conf is None or not conf.parent.is_dir():
        raise InputError("--min-conf needs confidence maps: pass a run folder with depth/ and "
                         "confidence/, or leave --min-conf out.")


def evaluate_depth(
    pred: Path,
    gt: Path,
    gt_scale: float | None = None,
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
    min_conf: float | None = None,
    on_image=None,
) -> DepthReport:
    """Evaluate the depth maps of ``pred`` against the ground truth of ``gt``.

    ``pred``/``gt``: folders (see :mod:`aacvp_cli.evaluation.maps`) or single files (then they
    are compared with each other whatever their names). ``gt_scale``: PNG units per metre.
    ``min_conf``: predictions with confidence below it count as missing.
    """
    pred_files, gt_files = collect_maps(Path(pred)), collect_maps(Path(gt), GT_NESTED)
    if Path(pred).is_file() and Path(gt).is_file():
        pred_files = {next(iter(gt_files)): next(iter(pred_files.values()))}
    matched = [n for n in gt_files if n in pred_files]
    if not matched and (Path(pred) / "gt_depth").is_dir() and (Path(gt) / "depth").is_dir():
        raise InputError(f"The two folders look swapped: {pred} holds gt_depth/ and {gt} "
                         f"depth/; the run folder comes first: aacvp eval depth {gt} {pred}")
    if not matched:
        raise InputError(f"None of the {len(pred_files)} predicted maps in {pred} has the name of "
                         f"one of the {len(gt_files)} ground-truth maps in {gt} (e.g. "
                         f"'{next(iter(pred_files))}' vs '{next(iter(gt_files))}').")
    check_confidence_folder(pred_files, min_conf)
    entries = _views_entries(pred_files)
    overall = DepthSums(thresholds=tuple(thresholds))
    images = []
    for name, gt_file in gt_files.items():
        result = _evaluate_one(name, gt_file, pred_files.get(name), entries.get(name),
                               gt_scale, tuple(thresholds), min_conf)
        images.append(result)
        overall = overall + result.sums
        if on_image is not None:
            on_image(name)
    unmatched = [n for n in pred_files if n not in gt_files]
    return DepthReport(images=images, overall=overall, unmatched=unmatched, min_conf=min_conf)


def _evaluate_one(name, gt_file, pred_file, entry, gt_scale, thresholds, min_conf):
    truth = read_depth(gt_file, gt_scale)
    if pred_file is None:
        return ImageDepthResult(name, "missing", depth_sums(None, truth, thresholds))
    pred, status = confident_prediction(pred_file, name, min_conf)
    if pred is None:
        return ImageDepthResult(name, status, depth_sums(None, truth, thresholds))
    size = (pred.shape[1], pred.shape[0])
    if pred.shape != truth.shape:
        affine = _affine(entry, pred.shape, truth.shape) if entry is not None else None
        pred = resample_nearest(pred, (truth.shape[1], truth.shape[0]), affine)
    return ImageDepthResult(name, status, depth_sums(pred, truth, thresholds), size)
