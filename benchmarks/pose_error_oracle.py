"""How well any matcher could do with wrong poses: the depth that a perfect matcher would find
on synthetic scenes whose poses ``perturb_poses.py`` turned, against the true depth.

For every reference of RUN's ``views.json`` (``eval_weights.py``'s run folder of the perturbed
scenes) and a grid of its pixels (every ``--step``-th), the reference pixel's true surface point
is projected with the **exact** poses into each source the run used that sees it (its true
correspondence, as a perfect matcher finds it); the oracle depth is the depth along the
reference pixel's ray, with the **perturbed** poses the network was given, whose projections
into those sources are nearest to the true correspondences (least squares over the sources, a
search of relative depth offsets from -30 % to +30 % in 0.02 % steps). The share of pixels
whose oracle depth is within 1 % of the truth is the ceiling of "within 1 %" at that pose
error; beside it, the run's own depth maps on the same pixels.

    python benchmarks/pose_error_oracle.py EXACT_SCENES PERTURBED_SCENES RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.evaluation.maps import read_depth  # noqa: E402
from aacvp_cli.geometry.camera import transform, unproject, world_to_pixels  # noqa: E402
from aacvp_cli.geometry.visibility import seen_by  # noqa: E402
from benchmarks.error_breakdown import _camera  # noqa: E402

OFFSETS = np.linspace(-0.3, 0.3, 3001)


def _cameras(scene: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per image name: K (3, 3) and cam_from_world (4, 4) of the scene's sparse model."""
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    return {image.name: _camera(image, rec) for image in rec.images.values()}


def oracle_depths(uv: np.ndarray, z: np.ndarray, ref: tuple, sources_true: list[tuple],
                  ref_claimed: tuple, sources_claimed: list[tuple],
                  seen: np.ndarray) -> np.ndarray:
    """(N,) oracle depths of N reference pixels ``uv`` (pixel-centre coordinates) of true depth
    ``z``; ``seen`` (S, N) says which source sees which pixel; each camera is ``(K, pose)``."""
    world = transform(unproject(uv, z, ref[0]), np.linalg.inv(ref[1]))
    # The claimed ray: points C + s * ray (world), s = 1 at the true depth z.
    centre = -ref_claimed[1][:3, :3].T @ ref_claimed[1][:3, 3]
    ray = transform(unproject(uv, z, ref_claimed[0]), np.linalg.inv(ref_claimed[1])) - centre
    scale = (1 + OFFSETS)[:, None, None]
    cost = np.zeros((len(OFFSETS), len(z)))
    for (K_t, T_t), (K_c, T_c), mask in zip(sources_true, sources_claimed, seen, strict=True):
        target, _ = world_to_pixels(world, K_t, T_t)  # (N, 2): the true correspondence
        base = (K_c @ (T_c[:3, :3] @ centre + T_c[:3, 3]))[None, None]  # (1, 1, 3)
        step = (ray @ T_c[:3, :3].T @ K_c.T)[None]  # (1, N, 3)
        homo = base + scale * step  # (D, N, 3): the trial points in the claimed source
        pix = homo[..., :2] / homo[..., 2:3]
        cost += np.where(mask[None], np.sum((pix - target[None]) ** 2, axis=2), 0.0)
    return z * (1 + OFFSETS[np.argmin(cost, axis=0)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("exact", type=Path, help="the exact synthetic scenes (aacvp synth)")
    parser.add_argument("perturbed", type=Path, help="their copies with perturbed poses")
    parser.add_argument("runs", nargs="+", type=Path, help="eval_weights.py run folders")
    parser.add_argument("--step", type=int, default=8, help="pixel grid step")
    args = parser.parse_args()
    rows: dict[str, list] = {"oracle": []}
    runs = {str(run): [] for run in args.runs}
    for scene in sorted(p for p in args.perturbed.glob("scene_*") if p.is_dir()):
        true_cams, claimed = _cameras(args.exact / scene.name), _cameras(scene)
        truth = {n: read_depth(args.exact / scene.name / "gt_depth" / f"{n}.pfm")
                 for n in true_cams}
        views = json.loads((args.runs[0] / scene.name / "views.json").read_text())
        for ref in views["references"]:
            name, srcs = ref["name"], [s["name"] for s in ref["sources"]]
            gt = truth[name]
            seen = np.stack([seen_by(gt, *true_cams[name], truth[s], *true_cams[s])
                             for s in srcs])[:, ::args.step, ::args.step]
            sub = gt[::args.step, ::args.step]
            v, u = np.mgrid[0:gt.shape[0]:args.step, 0:gt.shape[1]:args.step]
            keep = (sub > 0) & (seen.sum(0) >= 2)
            uv = np.stack([u[keep] + 0.5, v[keep] + 0.5], axis=1).astype(np.float64)
            z = sub[keep].astype(np.float64)
            depth = oracle_depths(uv, z, true_cams[name], [true_cams[s] for s in srcs],
                                  claimed[name], [claimed[s] for s in srcs], seen[:, keep])
            rows["oracle"].append(np.abs(depth - z) / z)
            for run in args.runs:
                pred = read_depth(run / scene.name / "depth" / f"{name}.pfm")
                runs[str(run)].append(np.abs(pred[::args.step, ::args.step][keep] - z) / z)
    rows.update(runs)
    print(f"\nPixels two or more of the run's sources see ({args.perturbed}, every "
          f"{args.step}th pixel)\n")
    print("| depth | pixels | within 1 % | within 2 % | median relative error |")
    print("|---|---:|---:|---:|---:|")
    for label, parts in rows.items():
        rel = np.concatenate(parts)
        print(f"| {label} | {rel.size:,} | {(rel < 0.01).mean():.3f} | {(rel < 0.02).mean():.3f} "
              f"| {np.median(rel):.4f} |")


if __name__ == "__main__":
    main()
