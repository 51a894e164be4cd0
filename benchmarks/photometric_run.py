"""Apply the photometric refinement (``inference.photometric``) to a finished run folder.

Run: ``python benchmarks/photometric_run.py PROJECT RUN OUT [--half 6 --step-px 0.5 ...]``.
Copies ``RUN`` (its depth maps, views.json, run.json, confidence) to ``OUT`` with every depth
map refined as the depth stage does (not those of images whose poses reproject at 1 px or
more) and, unless ``--network-confidence``, every confidence map times ``(1 + score) / 2`` as
the depth stage's default ``photometric`` confidence makes it (from a run whose confidence is
the finest level's), and prints the share of pixels refined and the seconds per view, so that
``aacvp eval depth OUT GT`` or ``aacvp eval sparse PROJECT OUT`` score it beside ``RUN``.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.inference.images import grey_levels, load_processed_image
from aacvp_cli.inference.photometric import PhotometricConfig, match_score, photometric_refine
from aacvp_cli.inference.runner import loose_poses
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import read_pfm, write_pfm
from aacvp_cli.io.views_json import read_views_json
from aacvp_cli.scene.colmap import load_scene
from aacvp_cli.scene.refine import posed_project


def grey(view, grid) -> torch.Tensor:
    return torch.from_numpy(grey_levels(load_processed_image(view, grid)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("project", type=Path)
    parser.add_argument("run", type=Path)
    parser.add_argument("out", type=Path)
    for name, value in vars(PhotometricConfig()).items():
        parser.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    parser.add_argument("--network-confidence", action="store_true",
                        help="leave the confidence maps as they are")
    args = parser.parse_args()
    cfg = PhotometricConfig(**{k: getattr(args, k) for k in vars(PhotometricConfig())})
    torch.set_num_threads(2)
    if args.out.exists():
        shutil.rmtree(args.out)
    shutil.copytree(args.run, args.out)
    posed, images, _ = posed_project(args.project, None, args.run)
    scene = load_scene(posed, images=images, out_dir=args.run, check_images=False)
    index = {v.image_id: v for v in scene.views}
    layout = OutputLayout(args.out)
    entries = read_views_json(layout.views_json).references
    loose = {scene.views[i].image_id for i in loose_poses(scene)}  # as the runner leaves out
    shares, seconds, skipped = [], [], 0
    for entry in entries:
        path = layout.depth(entry.name)
        if not path.is_file() or entry.processed is None:
            continue
        start = time.perf_counter()
        grid = entry.processed
        depth = read_pfm(path)
        ref_view = index[entry.image_id]
        srcs = [index[s.image_id] for s in entry.sources]
        src_grids = []
        for view in srcs:
            other = next((e for e in entries if e.image_id == view.image_id), None)
            src_grids.append(other.processed if other is not None and other.processed
                             else _scaled(view, grid))
        inverse = np.linalg.inv(ref_view.cam_from_world)
        inputs = (torch.from_numpy(depth), grey(ref_view, grid),
                  [grey(v, g) for v, g in zip(srcs, src_grids, strict=True)],
                  torch.from_numpy(grid.K), [torch.from_numpy(g.K) for g in src_grids],
                  [torch.from_numpy(v.cam_from_world @ inverse) for v in srcs], cfg)
        if entry.image_id in loose:
            skipped += 1
            score = match_score(*inputs)
        else:
            refined, keep, score = photometric_refine(*inputs)
            write_pfm(path, refined.numpy().astype(np.float32))
            shares.append(float(keep.float().mean()))
        if not args.network_confidence:
            conf_path = layout.confidence(entry.name)
            conf = read_pfm(conf_path) * (1.0 + score.numpy()) / 2.0
            write_pfm(conf_path, np.where(depth > 0, conf, 0.0).astype(np.float32))
        if entry.image_id in loose:
            continue
        seconds.append(time.perf_counter() - start)
    print(f"{len(shares)} maps, refined share {np.mean(shares):.3f}, "
          f"{np.mean(seconds):.2f} s per view, {skipped} not refined, only scored (their "
          f"poses reproject at 1 px or more) ({cfg})")


def _scaled(view, grid):
    from aacvp_cli.inference.images import processed_size

    return processed_size(view, max(grid.width, grid.height))


if __name__ == "__main__":
    main()
