"""How well fused temple clouds sit on the object: label-free checks on Middlebury templeRing.

Run: ``python benchmarks/bench_temple_cloud.py CLOUD.ply [CLOUD.ply ...] [--sparse]``.

The temple stands in front of a black background, so its silhouette in every photograph is the
set of pixels brighter than :data:`SILHOUETTE_GREY` (dilated by :data:`SILHOUETTE_MARGIN` pixels
for calibration and blur). A point on the object projects inside the silhouette in every image
that has it in frame; a point that bleeds into the background, or floats, does not. Per cloud:

- ``in bbox``: share of the points inside the object's bounding box of ``../shared/data/README.md``;
- ``silhouette agreement``: mean over the points in that box of the share of the images (with
  the point in frame) that see it inside the silhouette;
- ``in every silhouette``: share of those points inside the silhouette of every such image.

``--sparse`` adds the project's own sparse points as a row: COLMAP's SIFT triangulation (with
the published poses held fixed) is the reference a dense cloud should at least match.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"
#: Grey level (0-255) above which a temple pixel belongs to the object.
SILHOUETTE_GREY = 25
#: Pixels the silhouette is grown by (a (2 m + 1)^2 dilation).
SILHOUETTE_MARGIN = 3


def silhouettes(scene) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per image ``(K, cam_from_world, silhouette mask)``."""
    side = 2 * SILHOUETTE_MARGIN + 1
    out = []
    for view in scene.views:
        grey = cv2.imread(str(view.path), cv2.IMREAD_GRAYSCALE)
        mask = cv2.dilate((grey > SILHOUETTE_GREY).astype(np.uint8), np.ones((side, side)))
        out.append((view.K, view.cam_from_world, mask > 0))
    return out


def scores(xyz: np.ndarray, views, bbox: np.ndarray) -> dict:
    """The three shares of the module docstring for (N, 3) world points."""
    from aacvp_cli.evaluation.sparse import sample_at_points

    inside_box = np.all((xyz >= bbox[:3]) & (xyz <= bbox[3:]), axis=1)
    points = xyz[inside_box].astype(np.float64)
    outside = np.zeros(len(points), np.int64)
    framed = np.zeros(len(points), np.int64)
    for K, cam_from_world, mask in views:
        # 2 inside the silhouette, 1 outside it, 0 (from the sampler) outside the image.
        _, seen = sample_at_points(np.where(mask, 2.0, 1.0), K, cam_from_world, points)
        framed += seen > 0
        outside += seen == 1
    agreement = 1.0 - outside / np.maximum(framed, 1)
    return {"points": len(xyz), "in_bbox": float(inside_box.mean()) if len(xyz) else 0.0,
            "agreement": float(agreement.mean()) if len(points) else 0.0,
            "every": float(np.mean(outside == 0)) if len(points) else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clouds", type=Path, nargs="*")
    parser.add_argument("--project", type=Path, default=DATA / "temple_ring")
    parser.add_argument("--sparse", action="store_true", help="add the sparse points as a row")
    args = parser.parse_args()
    if not args.project.is_dir():
        sys.exit(f"skipped: no temple project at {args.project}")

    from aacvp_cli.io.ply import read_ply
    from aacvp_cli.scene.colmap import load_scene
    from benchmarks.suite_quality import temple_bbox

    scene = load_scene(args.project, check_images=False)
    views = silhouettes(scene)
    bbox = np.asarray(temple_bbox(args.project.parent))
    rows = [(str(cloud), scores(read_ply(cloud).xyz, views, bbox)) for cloud in args.clouds]
    if args.sparse:
        rows.append(("sparse points (SIFT, fixed poses)", scores(scene.points, views, bbox)))
    print("| cloud | points | in bbox | silhouette agreement | in every silhouette |")
    print("|---|---:|---:|---:|---:|")
    for name, s in rows:
        print(f"| {name} | {s['points']:,} | {s['in_bbox']:.3f} | {s['agreement']:.3f} | "
              f"{s['every']:.3f} |")


if __name__ == "__main__":
    main()
