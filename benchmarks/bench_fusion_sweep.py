"""Choose the fusion thresholds on synthetic scenes: how close ``aacvp fuse``'s points are to
the exact surface (precision), how much of the surface they cover (recall), per setting.

Run: ``python benchmarks/bench_fusion_sweep.py [--work work_out/fusion_sweep]``.

Scenes: ``aacvp synth`` seeds from 3,000,000 (never trained on, and not the model card's
held-out seeds 2,000,000+, so choosing thresholds here does not tune on a reported number).
Each scene is reconstructed once per confidence mode with the shipped weights and the default
settings (``--no-fuse``; resumed when the depth maps exist), then fused once per setting. One
setting changes one option from the defaults (a coordinate sweep, not a grid).

Reference surface: every view's exact depth map lifted to 3D (every second pixel). A fused
point is accurate when it lies within ``--tol`` (relative to the scene's median exact depth)
of the surface; a surface point is covered when a fused point lies that close. F is their
harmonic mean. Everything is written under ``--work``; ``--results`` gets the table
(markdown).
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
#: Seeds of the tuning scenes (training < 1,000,000; validation 1,000,000+; card 2,000,000+).
TUNING_SEED = 3_000_000


def settings(defaults) -> list[tuple[str, dict]]:
    """``(label, FusionConfig changes)``: the defaults, then one option changed at a time."""
    rows = [("defaults", {})]
    rows += [(f"--min-views {v}", {"min_views": v}) for v in (2, 4, 5) if v != defaults.min_views]
    rows += [(f"--max-depth-diff {v:g}", {"max_depth_diff": v}) for v in (0.003, 0.005, 0.02)
             if v != defaults.max_depth_diff]
    rows += [(f"--max-reproj {v:g}", {"max_reproj": v}) for v in (0.5, 2.0)
             if v != defaults.max_reproj]
    rows += [(f"--min-conf {v:g}", {"min_conf": v}) for v in (0.0, 0.2, 0.3, 0.5, 0.7, 0.9)
             if v != defaults.min_conf]
    rows += [(f"--min-texture {v:g}", {"min_texture": v}) for v in (0.0, 1.5, 3.0)
             if v != defaults.min_texture]
    rows += [(f"--max-color-diff {v:g}", {"max_color_diff": v}) for v in (10.0, 20.0, 40.0)
             if v != defaults.max_color_diff]
    rows += [("--min-texture 3 --max-color-diff 10", {"min_texture": 3.0, "max_color_diff": 10.0})]
    return rows


def make_scenes(work: Path, count: int, views: int, size: str) -> list[Path]:
    """The tuning scenes (generated once with ``aacvp synth``)."""
    folder = work / "synth"
    if len(list(folder.glob("*/synth.json"))) < count:
        subprocess.run([sys.executable, "-m", "aacvp_cli", "synth", str(folder), "--scenes",
                        str(count), "--views", str(views), "--size", size, "--seed",
                        str(TUNING_SEED)], check=True)
    return sorted(p.parent for p in folder.glob("*/synth.json"))[:count]


def reconstruct_all(scenes: list[Path], work: Path, mode: str) -> list[Path]:
    """Depth maps of every scene with ``confidence_mode=mode`` (resumed if there)."""
    from aacvp_cli.config import DepthConfig, InferenceConfig
    from aacvp_cli.pipeline import reconstruct

    config = InferenceConfig(depth=DepthConfig(confidence_mode=mode))
    runs = []
    for scene in scenes:
        run = work / f"runs_{mode}" / scene.name
        reconstruct(scene, out=run, config=config, fuse_cloud=False)
        runs.append(run)
    return runs


def exact_surface(scene_dir: Path, step: int = 2) -> tuple[np.ndarray, float]:
    """(N, 3) world points of every exact depth map (metres), and their median depth."""
    from aacvp_cli.data.gt_depth import read_gt_depth
    from aacvp_cli.geometry.camera import transform, unproject
    from aacvp_cli.scene.colmap import load_scene

    scene = load_scene(scene_dir)  # synthetic projects are in metres, like their gt_depth
    parts, depths = [], []
    for view in scene.views:
        depth = read_gt_depth(scene_dir, view.name)[::step, ::step]
        ys, xs = np.nonzero(depth > 0)
        z = depth[ys, xs].astype(np.float64)
        uv = np.stack([xs * step + 0.5, ys * step + 0.5], axis=1)  # pixel centres (COLMAP)
        parts.append(transform(unproject(uv, z, view.K), view.world_from_cam))
        depths.append(z)
    return np.concatenate(parts), float(np.median(np.concatenate(depths)))


def score(cloud: Path, surface: np.ndarray, tol: float) -> dict:
    """Precision, recall and F of ``cloud`` against ``surface`` at distance ``tol``."""
    from aacvp_cli.evaluation.cloud import CloudResult, nearest_distances
    from aacvp_cli.io.ply import read_ply

    xyz = read_ply(cloud).xyz.astype(np.float64)
    if len(xyz) == 0:
        return {"points": 0, "precision": 0.0, "recall": 0.0, "f": 0.0}
    summary = CloudResult(accuracy=nearest_distances(xyz, surface),
                          completeness=nearest_distances(surface, xyz),
                          threshold=tol, max_dist=None).summary()
    return {"points": len(xyz), "precision": summary["precision"],
            "recall": summary["recall"], "f": summary["f_score"]}


def sweep(scenes, runs_by_mode, work: Path, tol: float) -> list[dict]:
    """One row per (confidence mode, setting): the scores averaged over the scenes."""
    from aacvp_cli.config import FusionConfig
    from aacvp_cli.errors import InputError
    from aacvp_cli.fusion.fuse import run_fusion

    defaults = FusionConfig()
    surfaces = [exact_surface(scene) for scene in scenes]
    rows = []
    for mode, runs in runs_by_mode.items():
        for label, change in settings(defaults):
            if mode != "finest" and "min_conf" not in change and change:
                continue  # the confidence mode only matters through --min-conf
            config = dataclasses.replace(defaults, write_masks=False, preview=False, **change)
            scores, seconds = [], 0.0
            for scene, run, (surface, median_depth) in zip(scenes, runs, surfaces, strict=True):
                cloud = work / "clouds" / mode / f"{scene.name}.ply"
                cloud.parent.mkdir(parents=True, exist_ok=True)
                start = time.perf_counter()
                try:
                    run_fusion(scene, run, config, cloud=cloud)
                except InputError:  # everything filtered away
                    scores.append({"points": 0, "precision": 0.0, "recall": 0.0, "f": 0.0})
                    continue
                seconds += time.perf_counter() - start
                scores.append(score(cloud, surface, tol * median_depth))
            row = {k: float(np.mean([s[k] for s in scores])) for k in scores[0]}
            rows.append({"mode": mode, "setting": label, "seconds": seconds, **row})
            print(f"{mode:8s} {label:24s} F {row['f']:.3f}", flush=True)
    return rows


def table(rows: list[dict], header: str) -> str:
    lines = [header, "",
             "| confidence | setting | points / scene | precision | recall | F | fuse s |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['mode']} | {r['setting']} | {r['points']:,.0f} | "
                     f"{r['precision']:.3f} | {r['recall']:.3f} | {r['f']:.3f} | "
                     f"{r['seconds']:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "work_out" / "fusion_sweep")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--tol", type=float, default=0.005,
                        help="distance threshold as a fraction of the median exact depth")
    parser.add_argument("--modes", default="finest,product",
                        help="confidence modes to reconstruct with (comma-separated)")
    parser.add_argument("--results", type=Path, default=None)
    args = parser.parse_args()

    import torch

    from aacvp_cli.network.checkpoint import DEFAULT_WEIGHTS

    start = time.perf_counter()
    scenes = make_scenes(args.work, args.scenes, args.views, args.size)
    runs = {mode: reconstruct_all(scenes, args.work, mode) for mode in args.modes.split(",")}
    rows = sweep(scenes, runs, args.work, args.tol)
    weights = DEFAULT_WEIGHTS
    header = (f"Fusion settings on {len(scenes)} synthetic scenes (seeds {TUNING_SEED}+, "
              f"{args.views} views {args.size}), tolerance {args.tol:g} x median depth; "
              f"weights {weights.name}; torch {torch.__version__}, "
              f"{torch.get_num_threads()} threads; {time.perf_counter() - start:.0f} s.\n"
              f"Command: `python benchmarks/bench_fusion_sweep.py`")
    text = table(rows, header)
    print(text)
    if args.results is not None:
        args.results.write_text(text)


if __name__ == "__main__":
    main()
