"""How wide the synthetic families' depth ranges are, and how far one coarse plane moves their
pixels, next to the real projects' numbers (`plane_motion.py`, results_card.md session 31).

For each family and seed (8 views at 160 x 128, the coarse level of a 640 x 480 view), the
references 0, 3 and 6 with their neighbouring views as sources: the depth range from the
sparse points the reference observes (as training and inference take it,
``data.datasets.reference_depth_range``), and the coarse-level motion per plane of a 48-plane
inverse-depth sweep over it (``network.hypotheses.coarse_plane_motion``: median over the
pixels, mean over the sources that see them). Prints p10 / median / p90 of both.

    python benchmarks/synthetic_ranges.py [--families clutter facade object] [--seeds 30]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.config import SYNTH_FAMILIES  # noqa: E402
from aacvp_cli.data.datasets import reference_depth_range, scene_arrays  # noqa: E402
from aacvp_cli.data.synthetic import generate_scene  # noqa: E402
from aacvp_cli.network.hypotheses import coarse_plane_motion, coarse_planes  # noqa: E402

SIZE = (160, 128)
REFERENCES = (0, 3, 6)


def scene_rows(seed: int, family: str) -> list[tuple[float, float]]:
    """(range max / min, coarse pixels per plane) of each reference of one scene."""
    scene = generate_scene(seed, 8, SIZE, supersample=1, family=family)
    arrays = scene_arrays(scene)
    rows = []
    for ref in REFERENCES:
        sources = [v for v in (ref - 1, ref + 1) if 0 <= v < len(scene.names)]
        dmin, dmax = reference_depth_range(arrays, ref, sources)
        planes = coarse_planes(torch.tensor([dmin]), torch.tensor([dmax]), 48, SIZE[1], SIZE[0],
                               inverse=True)
        poses = torch.from_numpy(scene.cam_from_world).double()
        motion = coarse_plane_motion(
            torch.from_numpy(scene.K[ref])[None], [torch.from_numpy(scene.K[s])[None]
                                                   for s in sources],
            [(poses[s] @ torch.linalg.inv(poses[ref]))[None] for s in sources],
            [(SIZE[1], SIZE[0])] * len(sources), planes)[0]
        rows.append((dmax / dmin, motion))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", nargs="*", default=list(SYNTH_FAMILIES),
                        choices=SYNTH_FAMILIES)
    parser.add_argument("--seeds", type=int, default=30)
    args = parser.parse_args()
    print("| family | references | range max/min: p10 / median / p90 | "
          "coarse pixels per plane: p10 / median / p90 |")
    print("|---|---:|---|---|")
    for family in args.families:
        rows = np.array([row for seed in range(args.seeds) for row in scene_rows(seed, family)])
        ratio, motion = (np.percentile(rows[:, k], [10, 50, 90]) for k in (0, 1))
        print(f"| {family} | {len(rows)} | {' / '.join(f'{x:.2f}' for x in ratio)} | "
              f"{' / '.join(f'{x:.2f}' for x in motion)} |")


if __name__ == "__main__":
    main()
