"""Which level loses the depth: the residual level from the network's coarse depth or the truth's.

On the held-out validation scenes of a training cache (the training set-up: one reference and
two sources at the cache's crop size, ``--levels 1``, eval mode), per weight file:

- ``network``: the depth as trained and validated;
- ``coarse oracle``: the coarse level's depth replaced by the true coarse depth (training's
  2 x 2 ground-truth blocks; where a block has none the network's stays), then the residual
  level as usual: what the finest level makes of a perfect coarse start;
- ``gross coarse errors fixed``: only the coarse pixels more than ``--gross`` coarse planes off
  replaced by the truth.

Then the network's finest-level error by how far its coarse depth was off, in coarse planes
(inverse depth, the spacing of the default sweep of 48 whatever ``--coarse-planes`` sweeps;
each fine pixel takes its 2 x 2 block's). Prints Markdown tables.

    python benchmarks/coarse_oracle.py aacvp_cli/weights/aacvp_synthetic.pt \
        [--cache cache/synthetic320] [--size 320x256] [--scenes 8] [--coarse-planes 48] \
        [--seen-by N] [--threads 2]

``--seen-by N``: only the pixels at least N of the two sources see count (the same samples:
the mask draws no random numbers).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from aacvp_cli.config import DepthConfig  # noqa: E402
from aacvp_cli.data.datasets import CachedSceneDataset, SampleConfig  # noqa: E402
from aacvp_cli.network.checkpoint import model_from_payload, read_checkpoint  # noqa: E402
from aacvp_cli.network.hypotheses import epipolar_depth_step  # noqa: E402
from aacvp_cli.network.pyramid import level_intrinsics  # noqa: E402
from aacvp_cli.training.config import TrainConfig  # noqa: E402
from aacvp_cli.training.losses import ground_truth_pyramid  # noqa: E402
from aacvp_cli.training.train import collate, prepare_validation, run_batch  # noqa: E402

#: Bins of the coarse error, in coarse planes.
BINS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, float("inf"))


def plane_error(depth: torch.Tensor, truth: torch.Tensor, depth_min: torch.Tensor,
                depth_max: torch.Tensor, planes: int) -> torch.Tensor:
    """|1/depth - 1/truth| in coarse plane spacings (inverse depth). Shapes: (B, h, w)."""
    spacing = (1 / depth_min - 1 / depth_max)[:, None, None] / (planes - 1)
    return (1 / depth.clamp(min=1e-9) - 1 / truth.clamp(min=1e-9)).abs() / spacing


class CoarseSwap:
    """Wraps ``model.estimate_level``: the coarse level's depth is replaced where ``mask``."""

    def __init__(self, model, planes: int):
        self.original, self.planes = model.estimate_level, planes  # planes: unit of ``gross``
        self.truth: torch.Tensor | None = None
        self.gross: float | None = None  # None: replace every pixel with truth
        self.range: tuple[torch.Tensor, torch.Tensor] | None = None
        model.estimate_level = self

    def __call__(self, inputs, hypotheses, residual=False):
        out = self.original(inputs, hypotheses, residual)
        if residual or self.truth is None:
            return out
        keep = self.truth > 0
        if self.gross is not None:
            keep &= plane_error(out.depth, self.truth, *self.range, self.planes) > self.gross
        return dataclasses.replace(out, depth=torch.where(keep, self.truth, out.depth))


def pixels_per_plane(batch: dict, truth: torch.Tensor, planes: int) -> torch.Tensor:
    """Coarse pixels a source moves per coarse plane at the true depth (inverse-depth planes
    over the sample's range), averaged over the sources as ``plane_motion.py`` averages them.
    Shapes: truth (B, h, w) -> (N,)."""
    K = level_intrinsics(batch["K"], 1)
    depth = truth.clamp(min=1e-6)
    lo, hi = batch["depth_min"][:, None, None], batch["depth_max"][:, None, None]
    spacing = depth.square() * (1 / lo - 1 / hi) / (planes - 1)
    ref_inverse = torch.linalg.inv(batch["cam_from_world"][:, 0])
    motions = [spacing / epipolar_depth_step(depth, K[:, 0], [K[:, s]],
                                             [batch["cam_from_world"][:, s] @ ref_inverse])
               for s in range(1, K.shape[1])]
    return torch.stack(motions).mean(0)[truth > 0]


def finest_errors(depth: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Relative error and its mask (pixels with truth), finest level. Shapes: (B, H, W)."""
    valid = truth > 0
    return (depth - truth).abs() / truth.clamp(min=1e-9), valid


def accumulate(sums: list, rel: torch.Tensor, selected: torch.Tensor) -> None:
    """``sums`` += [sum of relative errors, pixels within 1 %, pixels] over ``selected``."""
    sums[0] += float(rel[selected].sum())
    sums[1] += float((rel[selected] < 0.01).sum())
    sums[2] += int(selected.sum())


def evaluate(path: Path, data, cfg: TrainConfig, gross: float) -> tuple[dict, list]:
    model = model_from_payload(read_checkpoint(path), path, None).eval()
    planes = DepthConfig().coarse_planes  # the unit of the bins and of "gross"
    swap = CoarseSwap(model, planes)
    rows = {"network": [0.0, 0.0, 0], "coarse oracle": [0.0, 0.0, 0],
            f"gross coarse errors (> {gross:g} planes) fixed": [0.0, 0.0, 0]}
    bins = [[0.0, 0.0, 0] for _ in BINS]  # one per bin, the last: no coarse truth
    motion = []
    with torch.no_grad():
        for i in range(len(data)):
            batch = collate([data[i]], torch.device("cpu"))
            truth = ground_truth_pyramid(batch["depth"], None, cfg.levels, cfg.gt_tolerance)
            swap.range = (batch["depth_min"], batch["depth_max"])
            motion.append(pixels_per_plane(batch, truth[-1], planes))
            for name, (coarse_truth, limit) in zip(rows, [(None, None), (truth[-1], None),
                                                          (truth[-1], gross)], strict=True):
                swap.truth, swap.gross = coarse_truth, limit
                out, gt, _, _ = run_batch(model, batch, cfg)
                rel, valid = finest_errors(out["depths"][0], gt[0])
                accumulate(rows[name], rel, valid)
                if coarse_truth is None:
                    coarse_err = plane_error(out["depths"][-1], truth[-1], *swap.range, planes)
                    coarse_err = torch.where(truth[-1] > 0, coarse_err, torch.nan)
                    up = torch.nn.functional.interpolate(coarse_err[:, None], size=rel.shape[-2:],
                                                         mode="nearest")[:, 0]
                    for b, (lo, hi) in enumerate(zip(BINS[:-1], BINS[1:], strict=True)):
                        accumulate(bins[b], rel, valid & (up >= lo) & (up < hi))
                    accumulate(bins[-1], rel, valid & up.isnan())
    return rows, bins, torch.cat(motion)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", type=Path, nargs="+")
    parser.add_argument("--cache", type=Path, default=Path("cache/synthetic320"))
    parser.add_argument("--size", default="320x256", help="crop WxH, the cache's training size")
    parser.add_argument("--scenes", type=int, default=8, help="validation scenes")
    parser.add_argument("--coarse-planes", type=int, default=48, help="planes of the sweep")
    parser.add_argument("--gross", type=float, default=2.0, help="coarse planes off = gross")
    parser.add_argument("--seen-by", type=int, default=0, help="count only pixels this "
                        "many sources see (0: every pixel with depth)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(out_dir=Path(tmp), cache_dir=args.cache, size=size, num_views=3,
                          levels=1, val_scenes=args.scenes, coarse_planes=args.coarse_planes)
        data = CachedSceneDataset(prepare_validation(cfg), SampleConfig(cfg.num_views, cfg.size,
                                                                    min_visible=args.seen_by),
                                  fixed_reference=True)
        print(f"{args.scenes} validation scenes of {args.cache}, {args.size}, 1 reference + 2 "
              "sources, levels 1 (coarse at half size), "
              f"{args.coarse_planes} coarse planes, eval mode, pixels seen by at least "
              f"{args.seen_by} sources\n")
        for path in args.weights:
            rows, bins, motion = evaluate(path, data, cfg, args.gross)
            print(f"### {path}\n\n| coarse depth | AbsRel | within 1 % |\n|---|---:|---:|")
            for name, (rel, within, n) in rows.items():
                print(f"| {name} | {rel / n:.4f} | {within / n:.3f} |")
            total = sum(b[2] for b in bins)
            err = sum(b[0] for b in bins)
            print("\n| network's coarse error (planes) | share of pixels | AbsRel | within 1 % "
                  "| contribution |\n|---|---:|---:|---:|---:|")
            labels = [f"{lo:g} to {hi:g}" for lo, hi in zip(BINS[:-1], BINS[1:], strict=True)]
            for label, (rel, within, n) in zip(labels + ["no coarse truth"], bins, strict=True):
                if n:
                    print(f"| {label} | {n / total:.3f} | {rel / n:.3f} | {within / n:.3f} | "
                          f"{rel / err:.3f} |")
            p10, p50, p90 = torch.quantile(motion.float(), torch.tensor([0.1, 0.5, 0.9])).tolist()
            print(f"\nCoarse pixels of motion per 48-plane spacing at the true depth: p10 "
                  f"{p10:.2f}, median {p50:.2f}, p90 {p90:.2f}; the residual planes span +-"
                  f"{DepthConfig().residual_planes / 4:g} coarse pixels.\n")


if __name__ == "__main__":
    main()
