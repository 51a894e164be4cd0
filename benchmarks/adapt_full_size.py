"""Does adapt's gain reach the full-size depth maps? The held-out points, scored on runs.

``aacvp adapt`` validates at the training cache's resolution. This scores full-size runs
(``aacvp reconstruct P --run RUN --no-fuse``, unadapted and with ``--weights .../adapted.pt``)
on the same seeded held-out split of the sparse points (``data.sparse_projects.held_out_split``,
as adapt draws it; every held-out point here, not only the reliable ones adapt validates on) and
on all points (which include the ones adapt trained on). Prints a markdown table.

    python benchmarks/adapt_full_size.py ../shared/data/kitchen_7scenes RUN_A RUN_B \\
        [--held-out 0.1] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.data.sparse_projects import held_out_split  # noqa: E402
from aacvp_cli.evaluation.sparse import check_scene  # noqa: E402
from aacvp_cli.scene.colmap import load_scene  # noqa: E402


def within_1(scene, run: Path, keep: np.ndarray | None) -> tuple[float, int]:
    """Share of the observations (of ``keep`` points) within 1 % and their number, over the
    images that have a depth map in ``run``."""
    overall = check_scene(scene, run, points=keep, skip_missing=True).overall
    return overall.shares()[0], overall.observations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("project", type=Path)
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--held-out", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print("| run | held-out observations | within 1 % (held-out) | within 1 % (all points) |")
    print("|---|---|---|---|")
    for run in args.runs:
        scene = load_scene(args.project, out_dir=run, check_images=False)
        held = held_out_split(len(scene.points), args.held_out, args.seed)
        share, count = within_1(scene, run, held)
        everything, _ = within_1(scene, run, None)
        print(f"| {run} | {count:,} | {share:.4f} | {everything:.4f} |")


if __name__ == "__main__":
    main()
