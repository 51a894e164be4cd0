"""Fit and check the depth stage's photometric confidence (``inference.photometric``).

The confidence combines the network's (``c``, the finest level's mass near its depth) with
the NCC score ``s`` of the final depth as ``sigmoid(a * (-log(1 - c) + k * (1 + s) / 2) + b)``.

- ``k`` (``SCORE_WEIGHT``) is chosen by how well the combination ranks errors
  (sparsification gain, ``evaluation.confidence``; outside 1 % as the error) on the
  ``--check PROJECT RUN`` pairs: sparse points of real projects, every pixel of synthetic
  projects with ``gt_depth/``. Each RUN is a run made without the photometric step
  (``--no-photometric``: the network's depth and confidence); it is refined and scored here
  as the depth stage does (``benchmarks/photometric_run.py``).
- ``a`` and ``b`` (``CONF_SCALE``, ``CONF_OFFSET``) are a logistic regression of "within 1 %"
  on the tuning scenes of ``bench_fusion_sweep.py`` (seeds 3,000,000+, 8 views at 640 x 480,
  reconstructed here with the shipped weights, ``--no-photometric``), for ``--fit-weight``.

Run: ``python benchmarks/fit_confidence.py [--work work_out/fusion_sweep24]
[--check PROJECT RUN ...] [--score-weights 8 16 32 64] [--fit-weight 32]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aacvp_cli.evaluation.confidence import sparsification  # noqa: E402
from aacvp_cli.evaluation.maps import read_depth  # noqa: E402
from aacvp_cli.inference.photometric import SCORE_WEIGHT, photometric_confidence  # noqa: E402
from benchmarks.bench_fusion_sweep import make_scenes  # noqa: E402
from benchmarks.photometric_run import refine_run  # noqa: E402


def nines(confidence: np.ndarray) -> np.ndarray:
    return -np.log1p(-np.clip(confidence, 0.0, 1.0 - 1e-7))


def dense_samples(project: Path, run: Path) -> dict[str, np.ndarray]:
    """Per pixel with truth and depth: rel (relative error), c (network), s (score)."""
    parts = {"rel": [], "c": [], "s": []}
    for item in refine_run(project, run):
        gt = read_depth(next((project / "gt_depth").glob(f"{item.name}.*")))
        ok = (gt > 0) & (item.depth > 0)
        parts["rel"].append(np.abs(item.depth - gt)[ok] / gt[ok])
        parts["c"].append(item.network_confidence[ok])
        parts["s"].append(item.score[ok])
    return {k: np.concatenate(v) for k, v in parts.items()}


def sparse_samples(project: Path, run: Path) -> dict[str, np.ndarray]:
    """Per sparse-point observation with depth: rel, c and s at its pixel."""
    from aacvp_cli.evaluation.sparse import (
        _run_entries,
        map_camera,
        observation_rows,
        sample_at_points,
    )
    from aacvp_cli.scene.colmap import load_scene
    from aacvp_cli.scene.refine import posed_project

    posed, images, _ = posed_project(project, None, run)
    scene = load_scene(posed, images=images, out_dir=run, check_images=False)
    entries, rows = _run_entries(run), observation_rows(scene)
    index = {view.name: i for i, view in enumerate(scene.views)}
    parts = {"rel": [], "c": [], "s": []}
    for item in refine_run(project, run):
        i = index[item.name]
        view, points = scene.views[i], scene.points[rows[i]]
        K = map_camera(view, entries.get(item.name), item.depth.shape)
        z, d = sample_at_points(item.depth, K, view.cam_from_world, points)
        # the maps at the same pixels: shift them so that 0 stays "no value"
        _, c = sample_at_points(np.where(item.depth > 0, item.network_confidence + 2, 0), K,
                                view.cam_from_world, points)
        _, s = sample_at_points(np.where(item.depth > 0, item.score + 2, 0), K,
                                view.cam_from_world, points)
        ok = d > 0
        parts["rel"].append(np.abs(d[ok] - z[ok]) / z[ok])
        parts["c"].append(c[ok] - 2), parts["s"].append(s[ok] - 2)
    return {k: np.concatenate(v) for k, v in parts.items()}


def ranking(samples: dict[str, np.ndarray], weight: float | None) -> np.ndarray:
    """The network's confidence (``weight`` None), its product with ``(1 + s) / 2`` (0) or
    ``-log(1 - c) + weight (1 + s) / 2``."""
    c, q = samples["c"], (1 + samples["s"]) / 2
    if weight is None:
        return c
    return c * q if weight == 0 else nines(c) + weight * q


def logistic_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """``(a, b)`` of ``P(y) = sigmoid(a x + b)`` by Newton's method."""
    design = np.stack([x, np.ones_like(x)], 1)
    w = np.zeros(2)
    for _ in range(50):
        p = 1.0 / (1.0 + np.exp(-design @ w))
        hessian = (design * (p * (1 - p))[:, None]).T @ design
        step = np.linalg.solve(hessian, design.T @ (y - p))
        w += step
        if np.abs(step).max() < 1e-9:
            break
    return float(w[0]), float(w[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "work_out" / "fit_confidence")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--check", nargs="*", default=[], type=Path, help="PROJECT RUN pairs")
    parser.add_argument("--score-weights", nargs="*", type=float, default=[8, 16, 32, 64])
    parser.add_argument("--fit-weight", type=float, default=SCORE_WEIGHT)
    args = parser.parse_args()
    if len(args.check) % 2:
        parser.error("--check takes PROJECT RUN pairs")
    torch.set_num_threads(2)
    from aacvp_cli.config import DepthConfig, InferenceConfig
    from aacvp_cli.pipeline import reconstruct

    tuning = []
    config = InferenceConfig(depth=DepthConfig(photometric=False))
    for scene in make_scenes(args.work, args.scenes, 8, "640x480"):
        run = args.work / "runs_network" / scene.name
        reconstruct(scene, out=run, config=config, fuse_cloud=False)
        tuning.append(dense_samples(scene, run))
    fit = {k: np.concatenate([t[k] for t in tuning]) for k in tuning[0]}
    sets = [("tuning scenes (pixels)", fit)]
    for project, run in zip(args.check[::2], args.check[1::2], strict=True):
        dense = (project / "gt_depth").is_dir()
        sets.append((f"{project.name} ({'pixels' if dense else 'sparse points'})",
                     (dense_samples if dense else sparse_samples)(project, run)))

    print("Sparsification gain (outside 1 % as the error; 1 = oracle, 0 = no ranking):\n")
    print("| confidence | " + " | ".join(name for name, _ in sets) + " |")
    print("|---|" + "---:|" * len(sets))
    rankings = [("network", None), ("network x (1 + s) / 2", 0.0)]
    rankings += [(f"-log(1 - c) + {k:g} (1 + s) / 2", k) for k in args.score_weights]
    for label, weight in rankings:
        gains = [sparsification((d["rel"] >= 0.01).astype(float), ranking(d, weight)).gain
                 for _, d in sets]
        print(f"| {label} | " + " | ".join(f"{g:.3f}" for g in gains) + " |")

    x = nines(fit["c"]) + args.fit_weight * (1 + fit["s"]) / 2
    y = (fit["rel"] < 0.01).astype(float)
    a, b = logistic_fit(x, y)
    print(f"\nFit on {len(y):,} tuning pixels (within 1 %: {y.mean():.3f}), k = "
          f"{args.fit_weight:g}: CONF_SCALE = {a:.4f}, CONF_OFFSET = {b:.4f}")
    shipped = photometric_confidence(torch.from_numpy(fit["c"]),
                                     torch.from_numpy(fit["s"])).numpy()
    print("\n| shipped confidence | share of pixels | within 1 % |\n|---|---:|---:|")
    edges = np.linspace(0, 1, 11)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (shipped >= lo) & (shipped < hi)
        if m.any():
            print(f"| {lo:.1f}-{hi:.1f} | {m.mean():.3f} | {y[m].mean():.3f} |")


if __name__ == "__main__":
    main()
