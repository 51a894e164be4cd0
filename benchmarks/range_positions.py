"""Where the true depths of the training cache sit in the depth ranges training gives them.

For the first ``--clutter`` clutter and ``--objects`` object scenes of the cache, every view
as the reference: its true depth pixels' positions in the range that training computes for it
(``data.datasets.reference_depth_range``: the sparse points the reference observes, as at
inference), in inverse depth as the coarse planes are placed (0 = near end, 1 = far end).
Compare with ``error_breakdown.py``'s "depth position" table of the held-out scenes.

    python benchmarks/range_positions.py --cache cache/synthetic --clutter 60 --objects 20
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.data.datasets import (  # noqa: E402
    list_cached,
    load_scene_arrays,
    reference_depth_range,
)
from aacvp_cli.scene.ranges import range_position  # noqa: E402

EDGES = [-np.inf, 0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0, np.inf]


def positions(arrays: dict, ref: int) -> np.ndarray:
    """(N,) positions of the reference's true depth pixels in its training range."""
    lo, hi = reference_depth_range(arrays, ref, [])
    depth = arrays["depths"][ref]
    return range_position(depth[depth > 0].astype(np.float64), lo, hi)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=Path("cache/synthetic"))
    parser.add_argument("--clutter", type=int, default=60)
    parser.add_argument("--objects", type=int, default=20)
    args = parser.parse_args()
    cached = list_cached(args.cache)
    files = ([p for p in cached if p.name.startswith("scene_")][: args.clutter]
             + [p for p in cached if p.name.startswith("object_")][: args.objects])
    if not files:
        raise SystemExit(f"no cached scenes under {args.cache}")
    parts = []
    for path in files:
        arrays = load_scene_arrays(path)
        parts += [positions(arrays, ref) for ref in range(len(arrays["depths"]))]
    pos = np.concatenate(parts)
    print(f"{len(files)} cached scenes, {pos.size:,} true depth pixels\n")
    print("| depth position (inverse depth, 0 = near) | share of pixels |")
    print("|---|---:|")
    for a, b in zip(EDGES[:-1], EDGES[1:], strict=True):
        print(f"| {a:g} to {b:g} | {((pos >= a) & (pos < b)).mean():.3f} |")


if __name__ == "__main__":
    main()
