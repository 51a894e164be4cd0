"""How far one coarse plane moves a pixel, per project: the aliasing of the coarse sweep.

For every reference of a finished run folder (its ``views.json``: sources, depth range and
processed size) and every sparse point the reference observes: the pixel motion in each
source when the point's inverse depth changes by one coarse plane spacing (``(1/dmin -
1/dmax) / (planes - 1)``, the sweep's range without ``--far-planes``), averaged over the
sources, in the processed image's pixels and in the coarse level's (``run.json``'s levels).
Prints a Markdown table, one row per project.

    python benchmarks/plane_motion.py PROJECT RUN [PROJECT RUN ...] [--planes 48]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from aacvp_cli.geometry.camera import transform, world_to_pixels  # noqa: E402
from aacvp_cli.scene.colmap import load_scene  # noqa: E402


def motion_per_plane(scene, entry: dict, planes: int) -> np.ndarray:
    """(N,) processed-image pixels of source motion per coarse plane, per observed point."""
    ref = scene.views[scene.view_index(entry["name"])]
    scale = entry["processed"]["width"] / ref.width
    rows = scene.point_index(ref.point_ids)
    world = scene.points[rows[rows >= 0]]
    cam = transform(world, ref.cam_from_world)
    depth = cam[:, 2]
    keep = depth > 0
    world, cam, depth = world[keep], cam[keep], depth[keep]
    lo, hi = entry["depth_range"]
    step = (1 / lo - 1 / hi) / (planes - 1)
    moved_cam = cam / depth[:, None] / (1 / depth + step)[:, None]  # same ray, 1 plane nearer
    moved = transform(moved_cam, ref.world_from_cam)
    motions = []
    for source in entry["sources"]:
        src = scene.views[scene.view_index(source["name"])]
        a, _ = world_to_pixels(world, src.K, src.cam_from_world)
        b, _ = world_to_pixels(moved, src.K, src.cam_from_world)
        motions.append(np.linalg.norm(a - b, axis=1) * scale)
    return np.mean(motions, axis=0) if motions else np.zeros(0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", type=Path, help="PROJECT RUN pairs")
    parser.add_argument("--planes", type=int, default=48, help="coarse planes")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        raise SystemExit("give PROJECT RUN pairs")
    print(f"| project | references | range max/min (median) | pixels per plane ({args.planes} "
          "planes): p10 / median / p90 | coarse pixels per plane: median | coarse level |")
    print("|---|---:|---:|---|---:|---|")
    for project_dir, run in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        scene = load_scene(project_dir, check_images=False, out_dir=run)
        views = json.loads((run / "views.json").read_text())["references"]
        levels = int(json.loads((run / "run.json").read_text())["config"]["levels"])
        motion = np.concatenate([motion_per_plane(scene, e, args.planes) for e in views])
        ratio = np.median([e["depth_range"][1] / e["depth_range"][0] for e in views])
        p10, p50, p90 = np.percentile(motion, [10, 50, 90])
        width = views[0]["processed"]["width"]
        print(f"| {project_dir.name} | {len(views)} | {ratio:.2f} | {p10:.2f} / {p50:.2f} / "
              f"{p90:.2f} | {p50 / 2**levels:.2f} | 1/{2**levels} of {width} px wide |")


if __name__ == "__main__":
    main()
