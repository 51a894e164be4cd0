"""A copy of a COLMAP project whose poses and points are refined by bundle adjustment, in the
original's frame and units: for projects whose poses come from elsewhere (SLAM, a tracker,
poses held fixed during triangulation) and reproject their own points poorly.

pycolmap's global bundle adjustment with the intrinsics held fixed, then the similarity
(scale, rotation, translation; Umeyama on the camera centres, ``pycolmap.estimate_sim3d``) that
brings the refined cameras back onto the original ones, so depth ranges and units stay as the
user had them. ``images`` is a symbolic link to the original's::

    python benchmarks/refine_poses.py ../shared/data/kitchen_7scenes work_out/kba/kitchen_7scenes
    python benchmarks/eval_weights.py W.pt --synth-scenes 0 --data work_out/kba \\
        --projects kitchen_7scenes --refs-per-project kitchen_7scenes=20

Prints the mean reprojection error before and after and how far the cameras moved.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pycolmap


def centres(rec: pycolmap.Reconstruction, ids: list[int]) -> np.ndarray:
    return np.array([rec.images[i].projection_center() for i in ids])


def refine(src: Path, dst: Path) -> None:
    rec = pycolmap.Reconstruction(str(src / "sparse" / "0"))
    ids = sorted(rec.images)
    rec.update_point_3d_errors()  # the stored errors may be stale (edited poses)
    before, error_before = centres(rec, ids), rec.compute_mean_reprojection_error()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    pycolmap.bundle_adjustment(rec, options)
    # Bundle adjustment leaves the gauge free (the kitchen's scale moved by 1.2x): put the
    # refined cameras back onto the original ones.
    back = pycolmap.estimate_sim3d(centres(rec, ids), before)
    if back is None:
        raise SystemExit("could not align the refined cameras to the original ones")
    rec.transform(back)
    moved = np.linalg.norm(centres(rec, ids) - before, axis=1)
    out = dst / "sparse" / "0"
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
    link = dst / "images"
    if not link.exists():
        link.symlink_to((src / "images").resolve(), target_is_directory=True)
    print(f"{src.name}: mean reprojection error {error_before:.3f} -> "
          f"{rec.compute_mean_reprojection_error():.3f} px; camera centres moved by a median "
          f"{np.median(moved):.4g}, at most {moved.max():.4g} (units of the project; extent "
          f"{np.ptp(before, axis=0).max():.4g})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("project", type=Path, help="a COLMAP project (images/, sparse/0/)")
    parser.add_argument("out", type=Path, help="where the refined copy goes")
    args = parser.parse_args()
    refine(args.project, args.out)


if __name__ == "__main__":
    main()
