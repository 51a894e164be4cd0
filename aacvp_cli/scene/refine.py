"""Bundle adjustment of a project's sparse model, in the project's own frame and units: for
poses from SLAM, a tracker or another tool that reproject the sparse points poorly (the depth
network needs poses that agree with the images to about a pixel; README "Limitations").

pycolmap's global bundle adjustment with the intrinsics held fixed, then the similarity
(Umeyama on the camera centres, ``pycolmap.estimate_sim3d``) that puts the refined cameras back
onto the original ones: bundle adjustment leaves scale, rotation and position free (on the
kitchen it moved the scale by 1.2x), and depth ranges and outputs must stay in the user's units.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.scene.colmap import read_reconstruction

#: Below this mean reprojection error (px) the poses already agree with the images; refining
#: them then gained nothing on the scenes measured and cost 0.19 of the temple's sparse check.
WELL_POSED_ERROR = 1.0


@dataclass(frozen=True)
class RefineReport:
    """What the refinement did: mean reprojection errors (px, recomputed from the poses),
    how far the camera centres moved (project units) and the cameras' extent (largest side of
    their bounding box, same units)."""

    images: int
    points: int
    error_before: float
    error_after: float
    moved_median: float
    moved_max: float
    extent: float


def _centres(rec, ids: list[int]) -> np.ndarray:
    return np.array([rec.images[i].projection_center() for i in ids])


def refine_model(model_dir: Path, out_dir: Path) -> RefineReport:
    """Write the bundle-adjusted model of ``model_dir`` to ``out_dir`` (binary; written to a
    temporary folder beside it, then moved into place). ``InputError`` when the model has too
    few images or points to adjust."""
    import pycolmap

    rec = read_reconstruction(model_dir)
    ids = sorted(rec.images)
    if len(ids) < 3 or rec.num_points3D() < 10:
        raise InputError(f"The model in {model_dir} has {len(ids)} images and "
                         f"{rec.num_points3D()} points: too few to refine.")
    rec.update_point_3d_errors()  # the stored errors may be stale (edited poses)
    before, error_before = _centres(rec, ids), rec.compute_mean_reprojection_error()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    pycolmap.bundle_adjustment(rec, options)
    back = pycolmap.estimate_sim3d(_centres(rec, ids), before)
    if back is None:
        raise InputError(f"The refined cameras of {model_dir} could not be aligned with the "
                         "original ones (are the camera centres all in one place?).")
    rec.transform(back)
    moved = np.linalg.norm(_centres(rec, ids) - before, axis=1)
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    partial = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    rec.write(str(partial))
    shutil.rmtree(out_dir, ignore_errors=True)
    partial.rename(out_dir)
    return RefineReport(len(ids), rec.num_points3D(), float(error_before),
                        float(rec.compute_mean_reprojection_error()), float(np.median(moved)),
                        float(moved.max()), float(np.ptp(before, axis=0).max()))
