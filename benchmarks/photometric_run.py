"""Apply the photometric refinement (``inference.photometric``) to a finished run folder.

Run: ``python benchmarks/photometric_run.py PROJECT RUN OUT [--half 6 --step-px 0.5 ...]``.
Copies ``RUN`` (its depth maps, views.json, run.json, confidence) to ``OUT`` with every depth
map refined as the depth stage does (not those of images whose poses reproject at 1 px or
more: those are only scored) and, unless ``--network-confidence``, every confidence map made
as the depth stage's default ``photometric`` confidence makes it
(``inference.photometric.photometric_confidence``, from a run whose confidence is the finest
level's), and prints the share of pixels refined and the seconds per view, so that ``aacvp
eval depth OUT GT`` or ``aacvp eval sparse PROJECT OUT`` score it beside ``RUN``.
"""

from __future__ import annotations

import argparse
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.inference.images import grey_levels, load_processed_image
from aacvp_cli.inference.photometric import PhotometricConfig, photometric_confidence
from aacvp_cli.inference.predict import ViewInput, refine_photometrically
from aacvp_cli.inference.runner import loose_poses
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import read_pfm, write_pfm
from aacvp_cli.io.views_json import read_views_json
from aacvp_cli.scene.colmap import load_scene
from aacvp_cli.scene.refine import posed_project


@dataclass
class RefinedMap:
    """One reference of a run: its name, the run's depth and confidence (H, W), the depth
    the depth stage would end with, where it was refined (None: a loose pose, only scored),
    the score of that depth and the seconds it took."""

    name: str
    network_depth: np.ndarray
    network_confidence: np.ndarray
    depth: np.ndarray
    refined: np.ndarray | None
    score: np.ndarray
    seconds: float


def grey(view, grid) -> torch.Tensor:
    return torch.from_numpy(grey_levels(load_processed_image(view, grid)))


def view_input(view, size) -> ViewInput:
    """What ``predict.refine_photometrically`` reads of a view: its processed camera and grey
    image (no features)."""
    return ViewInput([], size.K, view.cam_from_world, size.height, size.width, grey(view, size))


def refine_run(project: Path, run: Path, cfg: PhotometricConfig | None = None
               ) -> Iterator[RefinedMap]:
    """Every depth map of ``run`` (made without the photometric step) as the depth stage
    would refine and score it, with the poses the run used."""
    posed, images, _ = posed_project(project, None, run)
    scene = load_scene(posed, images=images, out_dir=run, check_images=False)
    index = {v.image_id: v for v in scene.views}
    layout = OutputLayout(run)
    entries = read_views_json(layout.views_json).references
    loose = {scene.views[i].image_id for i in loose_poses(scene)}  # as the runner leaves out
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
        trusted = entry.image_id not in loose
        result = refine_photometrically(
            torch.from_numpy(depth), view_input(ref_view, grid),
            [view_input(v, g) for v, g in zip(srcs, src_grids, strict=True)], trusted, cfg)
        final, score = result.depth.numpy(), result.score.numpy()
        refined = result.refined.numpy() if trusted else None
        yield RefinedMap(entry.name, depth, read_pfm(layout.confidence(entry.name)), final,
                         refined, score, time.perf_counter() - start)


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
    layout = OutputLayout(args.out)
    shares, seconds, skipped = [], [], 0
    for item in refine_run(args.project, args.run, cfg):
        if item.refined is None:
            skipped += 1
        else:
            write_pfm(layout.depth(item.name), item.depth.astype(np.float32))
            shares.append(float(item.refined.mean()))
            seconds.append(item.seconds)
        if not args.network_confidence:
            conf = photometric_confidence(torch.from_numpy(item.network_confidence),
                                          torch.from_numpy(item.score)).numpy()
            write_pfm(layout.confidence(item.name),
                      np.where(item.depth > 0, conf, 0.0).astype(np.float32))
    print(f"{len(shares)} maps, refined share {np.mean(shares):.3f}, "
          f"{np.mean(seconds):.2f} s per view, {skipped} not refined, only scored (their "
          f"poses reproject at 1 px or more) ({cfg})")


def _scaled(view, grid):
    from aacvp_cli.inference.images import processed_size

    return processed_size(view, max(grid.width, grid.height))


if __name__ == "__main__":
    main()
