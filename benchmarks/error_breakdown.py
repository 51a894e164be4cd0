"""Where the depth error of synthetic scenes comes from: AbsRel split by visibility, depth and
distance to a depth edge.

For each (RUN, SCENES) pair (``eval_weights.py``'s folders: RUN holds one run folder per scene,
SCENES the ``aacvp synth`` projects with ``gt_depth/``): every reference of each scene's
``views.json``, its depth map against the ground truth, pixel by pixel, pooled over scenes.

- visible in N sources: the reference pixel, lifted with its true depth and projected into
  each source the run used, lands on that source's true surface (within 3 % of its depth):
  0 means no source sees it, so no plane sweep can find it; and the same against every other
  view of the scene (how many views see it at all, chosen as sources or not);
- depth position: where the true depth sits in the reference's depth range, in inverse depth
  (0 = near end, 1 = far end), as the coarse planes are placed;
- distance to a depth edge: pixels to the nearest jump of more than 10 % in true depth;
- motion per 1 %: how many pixels the reference pixel's point moves, in the source that sees
  it with the widest parallax, when its depth grows by 1 % (``geometry.visibility``): within
  1 % needs matching finer than that; under a quarter pixel, triangulation itself is the limit;
- bias by depth position: for the pixels two or more sources see, where the predicted depth
  sits in the range against where the true one does (median of the signed difference, in
  the same 0-1 inverse-depth units; negative = predicted nearer than true).

"contribution" is the share of the total absolute relative error from those pixels.

    python benchmarks/error_breakdown.py RUN SCENES [RUN SCENES ...]

SCENES may also be one project with ``gt_depth/`` (PFM or 16-bit PNG, as ``make demo``'s
``sample_data/synthetic_room``), RUN then its run folder.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from aacvp_cli.data.gt_depth import read_gt_depth
from aacvp_cli.evaluation.maps import read_depth
from aacvp_cli.geometry.visibility import count_and_motion, visible_count
from aacvp_cli.scene.ranges import range_position

EDGE_JUMP = 0.10


def _camera(image: pycolmap.Image, rec: pycolmap.Reconstruction):
    pose = np.eye(4)
    pose[:3] = image.cam_from_world().matrix()
    return rec.cameras[image.camera_id].calibration_matrix(), pose


def edge_distance(gt: np.ndarray) -> np.ndarray:
    """(H, W) distance in pixels to the nearest true-depth jump of more than ``EDGE_JUMP``."""
    log_depth = np.log(np.maximum(gt, 1e-9)).astype(np.float32)
    jump = np.zeros(gt.shape, dtype=bool)
    jump[:, 1:] |= np.abs(np.diff(log_depth, axis=1)) > np.log1p(EDGE_JUMP)
    jump[1:, :] |= np.abs(np.diff(log_depth, axis=0)) > np.log1p(EDGE_JUMP)
    return cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 3)


def bias_cells(true_pos: np.ndarray, pred_pos: np.ndarray) -> str:
    """``median predicted | median predicted - true | share within 0.02`` of some pixels'
    range positions, as Markdown cells."""
    diff = pred_pos - true_pos
    return (f"{np.median(pred_pos):.2f} | {np.median(diff):+.3f} | "
            f"{(np.abs(diff) < 0.02).mean():.2f}")


def collect(run: Path, scenes: Path, every_view: bool = False) -> dict[str, np.ndarray]:
    """Per pixel with truth and prediction: rel (relative error), visible, position, edge
    (and, with ``every_view``, visible_any: how many of the scene's other views see it)."""
    parts: dict[str, list[np.ndarray]] = {"rel": [], "visible": [], "position": [], "edge": [],
                                          "predicted": [], "visible_any": [], "motion": []}
    if (scenes / "gt_depth").is_dir():  # one project (sample_data/synthetic_room): RUN is its run
        pairs = [(scenes, run)]
    else:
        pairs = [(p, run / p.name) for p in sorted(scenes.glob("scene_*"))
                 if (run / p.name).is_dir()]
    for scene, scene_run in pairs:
        views = json.loads((scene_run / "views.json").read_text())
        rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
        by_name = {im.name: im for im in rec.images.values()}
        truth = {name: read_gt_depth(scene, name) for name in by_name}
        for ref in views["references"]:
            name = ref["name"]
            pred_file = scene_run / "depth" / f"{name}.pfm"
            if not pred_file.is_file():
                continue
            gt, pred = truth[name], read_depth(pred_file)
            if pred.shape != gt.shape:
                raise SystemExit(f"{pred_file}: {pred.shape} vs truth {gt.shape}: run the "
                                 "synthetic scenes at full size")
            K, T = _camera(by_name[name], rec)
            sources = [(truth[s["name"]], *_camera(by_name[s["name"]], rec))
                       for s in ref["sources"]]
            lo, hi = ref["depth_range"]
            ok = (gt > 0) & (pred > 0)
            safe = np.maximum(gt, 1e-9)
            parts["rel"].append((np.abs(pred - gt) / safe)[ok])
            visible, motion = count_and_motion(gt, K, T, sources)
            parts["visible"].append(visible[ok])
            parts["motion"].append(motion[ok])
            if every_view:
                others = [(truth[n], *_camera(by_name[n], rec)) for n in by_name if n != name]
                parts["visible_any"].append(visible_count(gt, K, T, others)[ok])
            parts["position"].append(range_position(gt, lo, hi)[ok])
            parts["predicted"].append(range_position(pred, lo, hi)[ok])
            parts["edge"].append(edge_distance(gt)[ok])
    if not parts["rel"]:
        raise SystemExit(f"no depth maps of {scenes} under {run}")
    return {k: np.concatenate(v) for k, v in parts.items() if v}


def table(title: str, rel: np.ndarray, bins: list[tuple[str, np.ndarray]]) -> None:
    print(f"\n| {title} | share of pixels | AbsRel | within 1 % | contribution |")
    print("|---|---:|---:|---:|---:|")
    for label, mask in bins:
        if mask.any():
            print(f"| {label} | {mask.mean():.3f} | {rel[mask].mean():.3f} | "
                  f"{(rel[mask] < 0.01).mean():.3f} | {rel[mask].sum() / rel.sum():.3f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", type=Path, help="RUN SCENES [RUN SCENES ...]")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give RUN SCENES pairs")
    for run, scenes in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        d = collect(run, scenes, every_view=True)
        rel = d["rel"]
        print(f"\n### {run} ({len(rel):,} pixels): AbsRel {rel.mean():.3f}, within 1 % "
              f"{(rel < 0.01).mean():.3f}")
        most = int(d["visible"].max())
        table("visible in", rel,
              [(f"{n} sources", d["visible"] == n) for n in range(most + 1)])
        table("visible in, of every other view", rel,
              [(f"{n} views", np.minimum(d["visible_any"], 3) == n) for n in range(3)]
              + [("3 or more views", d["visible_any"] >= 3)])
        pos = d["position"]
        table("depth position (inverse depth, 0 = near)", rel,
              _ranges(pos, [-np.inf, 0.2, 0.4, 0.6, 0.8, np.inf]))
        table("pixels to a depth edge", rel,
              _ranges(d["edge"], [0, 2, 4, 8, 16, 32, np.inf]))
        motion = d["motion"]
        table("pixels a 1 % deeper point moves in the best seeing source", rel,
              [("no source sees it", motion == 0)]
              + [(label, mask & (motion > 0))
                 for label, mask in _ranges(motion, [0, 0.1, 0.25, 0.5, 1, 2, np.inf])])
        seen = d["visible"] >= 2
        bias_table(pos[seen], d["predicted"][seen],
                   _ranges(pos[seen], [-np.inf, 0.2, 0.4, 0.6, 0.8, np.inf]))


def bias_table(true_pos: np.ndarray, pred_pos: np.ndarray,
               bins: list[tuple[str, np.ndarray]]) -> None:
    """Per bin of true position: share, median predicted position, median signed error and
    the share within 0.02 of the range (pixels seen by two or more sources)."""
    print("\n| true depth position, seen by >= 2 sources | share of those pixels | median "
          "predicted position | median predicted - true | within 0.02 |")
    print("|---|---:|---:|---:|---:|")
    for label, mask in bins:
        if mask.any():
            print(f"| {label} | {mask.mean():.3f} | {bias_cells(true_pos[mask], pred_pos[mask])} |")


def _ranges(values: np.ndarray, edges: list[float]) -> list[tuple[str, np.ndarray]]:
    return [(f"{a:g} to {b:g}", (values >= a) & (values < b))
            for a, b in zip(edges[:-1], edges[1:], strict=True)]


if __name__ == "__main__":
    main()
