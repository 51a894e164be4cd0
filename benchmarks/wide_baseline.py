"""A copy of a project that keeps every K-th image of its sparse model: the same cameras and
points with K times the baseline between neighbours, a wide-baseline check of a training
project (the coarse sweep moves a pixel about K times as far per plane)::

    python benchmarks/wide_baseline.py ../shared/data/train/pavilion_chair 4 \
        work_out/wide/pavilion_chair_wide4
    python benchmarks/plane_motion.py work_out/wide/pavilion_chair_wide4 RUN

DST gets ``sparse/0`` written by pycolmap with the other images' frames deregistered (their
observations and the points left with fewer than two go with them) and ``images/`` as one
symbolic link per kept image. Images are taken in the order of their sorted names.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.mixed_lighting import link_to  # noqa: E402


def thin(src: Path, every: int, dst: Path) -> tuple[int, int]:
    """Write ``dst`` (see the module docstring); returns (images kept, points kept)."""
    if every < 1:
        raise SystemExit(f"K must be at least 1, not {every}")
    model = pycolmap.Reconstruction(str(src / "sparse" / "0"))
    images = sorted(model.images.values(), key=lambda image: image.name)
    kept = [image for index, image in enumerate(images) if index % every == 0]
    dropped = {image.frame_id for image in images} - {image.frame_id for image in kept}
    for frame_id in sorted(dropped):
        model.deregister_frame(frame_id)
    (dst / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    model.write(str(dst / "sparse" / "0"))
    (dst / "images").mkdir(parents=True, exist_ok=True)
    for image in kept:
        link_to(src / "images" / image.name, dst / "images" / image.name)
    return len(kept), model.num_points3D()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="COLMAP project (images/, sparse/0)")
    parser.add_argument("every", type=int, help="keep every K-th image")
    parser.add_argument("dst", type=Path)
    args = parser.parse_args()
    images, points = thin(args.src, args.every, args.dst)
    print(f"{args.dst}: {images} images, {points} points")


if __name__ == "__main__":
    main()
