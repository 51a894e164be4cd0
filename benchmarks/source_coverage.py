"""Would a coverage-aware choice of sources see more of each reference? (no network involved)

The depth stage takes each reference's ``num_src`` best-scoring views (``scene.views``: the
sum over shared sparse points of an angle weight), which can pick four views that see the
same part of the reference. This compares, on synthetic projects with true depth, the share
of reference pixels that 0, 1 and 2+ of the chosen sources see (``geometry.visibility``)
for that choice, for a greedy one that discounts points already seen by two chosen
sources: each next source maximises ``sum_p w(angle_p) * g(c_p)`` over the reference's
points ``p`` it shares, ``c_p`` the chosen sources already seeing ``p`` with a positive
weight, ``g(c) = 1`` for ``c < 2`` and ``0.5 ** (c - 1)`` after; and for the greedy choice on
the true visibility itself (the oracle: most pixels seen by two sources, then by one).

    python benchmarks/source_coverage.py sample_data/synthetic_room work_out/s25/synth
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.data.gt_depth import read_gt_depth  # noqa: E402
from aacvp_cli.geometry.visibility import seen_by, visible_count  # noqa: E402
from aacvp_cli.scene.colmap import load_scene  # noqa: E402
from aacvp_cli.scene.views import MIN_SCORE, angle_weight, select_sources  # noqa: E402


def point_weights(scene, centers: np.ndarray, ref: int) -> np.ndarray:
    """(points of ref, V) angle weight of each of the reference's points in each other view
    (centers: (V, 3) camera centres)."""
    rows = [i for i, track in enumerate(scene.tracks) if ref in track]
    weights = np.zeros((len(rows), len(scene.views)))
    for k, i in enumerate(rows):
        others = np.array([v for v in scene.tracks[i] if v != ref], dtype=np.int64)
        a = centers[ref] - scene.points[i]
        b = centers[others] - scene.points[i]
        cos = b @ a / np.maximum(np.linalg.norm(b, axis=1) * np.linalg.norm(a), 1e-300)
        weights[k, others] = angle_weight(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return weights


def greedy_sources(weights: np.ndarray, ref: int, num_src: int) -> list[int]:
    """Coverage-discounted greedy choice among views scoring at least MIN_SCORE."""
    candidates = [v for v in np.flatnonzero(weights.sum(0) >= MIN_SCORE) if v != ref]
    seen = np.zeros(len(weights))
    chosen: list[int] = []
    while candidates and len(chosen) < num_src:
        gain = np.where(seen < 2, 1.0, 0.5 ** np.maximum(seen - 1, 0))
        values = [(weights[:, v] * gain).sum() for v in candidates]
        best = candidates.pop(int(np.argmax(values)))
        chosen.append(int(best))
        seen += weights[:, best] > 0
    return chosen


def oracle_sources(scene, truth, ref: int, num_src: int) -> list[int]:
    """Greedy on the true visibility: each next source adds the most pixels seen twice (ties:
    seen once); the bound a choice from sparse points could reach."""
    view = scene.views[ref]
    K, T = camera(view)
    gt = truth[view.name]
    seen = {v: seen_by(gt, K, T, truth[o.name], *camera(o)) for v, o in enumerate(scene.views)
            if v != ref}
    count = np.zeros(gt.shape, dtype=np.int32)
    chosen: list[int] = []
    while seen and len(chosen) < num_src:
        values = {v: ((count + s) >= 2).sum() * 1e6 + ((count + s) >= 1).sum()
                  for v, s in seen.items()}
        best = max(values, key=values.get)
        count += seen.pop(best)
        chosen.append(best)
    return chosen


def camera(view):
    return view.K, view.cam_from_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("projects", nargs="+", type=Path,
                        help="projects with gt_depth/, or folders of scene_* projects")
    parser.add_argument("--num-src", type=int, default=4)
    args = parser.parse_args()
    print("| projects | choice | pixels 0 sources see | 1 source | 2 or more | 3 or more |")
    print("|---|---|---:|---:|---:|---:|")
    for root in args.projects:
        scenes = [root] if (root / "gt_depth").is_dir() else sorted(root.glob("scene_*"))
        counts = {"score (today)": [], "coverage greedy": [], "oracle (true depth)": []}
        for project in scenes:
            scene = load_scene(project)
            truth = {v.name: read_gt_depth(project, v.name) for v in scene.views}
            chosen = {s.ref: s.sources for s in select_sources(scene, args.num_src)}
            centers = np.array([v.center for v in scene.views]).reshape(-1, 3)
            for ref, view in enumerate(scene.views):
                K, T = camera(view)
                gt = truth[view.name]
                weights = point_weights(scene, centers, ref)
                picks = {"score (today)": chosen[ref],
                         "coverage greedy": greedy_sources(weights, ref, args.num_src),
                         "oracle (true depth)": oracle_sources(scene, truth, ref, args.num_src)}
                for label, sources in picks.items():
                    srcs = [(truth[scene.views[s].name], *camera(scene.views[s]))
                            for s in sources]
                    counts[label].append(visible_count(gt, K, T, srcs)[gt > 0])
        for label, parts in counts.items():
            c = np.concatenate(parts)
            print(f"| {root} ({len(scenes)}) | {label} | {(c == 0).mean():.3f} | "
                  f"{(c == 1).mean():.3f} | {(c >= 2).mean():.3f} | {(c >= 3).mean():.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
