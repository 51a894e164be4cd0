"""A copy of a project whose images alternate between two renderings of the same views, so that
most references are matched against sources under other lighting: the harder check of a
training project that `eval_weights.py` scores beside the plain one::

    python benchmarks/mixed_lighting.py ../shared/data/train/pavilion_chair images_sunset \
        work_out/mixed/pavilion_chair_mixed
    python benchmarks/eval_weights.py W.pt --synth-scenes 0 \
        --projects pavilion_chair work_out/mixed/pavilion_chair_mixed \
        --data ../shared/data/train --refs-per-project pavilion_chair_mixed=20

DST gets ``sparse`` as a symbolic link to SRC's model and ``images/`` as one symbolic link per
file: images in even places of the sorted names from SRC's ``images/``, the others from
``SRC/OTHER`` (the same file names, the same cameras; only the illumination differs). Sources
are picked by covisibility, so the neighbours of a reference come from both renderings.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def link_to(target: Path, link: Path) -> None:
    """Make ``link`` a symbolic link to ``target``'s absolute path, replacing what is there."""
    if link.is_symlink() or link.exists():
        link.unlink()
    os.symlink(target.resolve(), link)


def mix(src: Path, other: str, dst: Path) -> tuple[int, int]:
    """Write ``dst`` (see the module docstring); returns (images from SRC/images, from OTHER)."""
    names = sorted(p.name for p in (src / "images").iterdir() if p.is_file())
    missing = [n for n in names if not (src / other / n).is_file()]
    if missing:
        raise SystemExit(f"{src / other} lacks {len(missing)} of the images, e.g. {missing[0]}")
    (dst / "images").mkdir(parents=True, exist_ok=True)
    for index, name in enumerate(names):
        link_to(src / ("images" if index % 2 == 0 else other) / name, dst / "images" / name)
    sparse = dst / "sparse"
    if not sparse.exists():
        os.symlink((src / "sparse").resolve(), sparse)
    return (len(names) + 1) // 2, len(names) // 2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="COLMAP project (images/, sparse/)")
    parser.add_argument("other", help="folder of SRC with the other rendering, same file names")
    parser.add_argument("dst", type=Path)
    args = parser.parse_args()
    first, second = mix(args.src, args.other, args.dst)
    print(f"{args.dst}: {first} images from images/, {second} from {args.other}/")


if __name__ == "__main__":
    main()
