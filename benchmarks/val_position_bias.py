"""The depth bias by position in the range on the validation scenes, at the training scale.

Every view of each validation scene in the cache as the reference, with its two best
sources, at 160 x 128 without zoom or colour jitter, through the network as training's
validation runs it (eval mode, one residual level); per bin of the true depth's position in
the range (inverse depth, 0 = near end, 1 = far end): the share of pixels, the median
predicted position, the median signed difference (negative = predicted nearer) and the share
within 0.02 of the range, for all pixels and for those at least one source sees
(``geometry/visibility.py``). ``error_breakdown.py`` gives the same at 640 x 480 through the CLI.
``--far-planes K``: the coarse sweep ends K plane spacings beyond the range, as ``aacvp train
--far-planes K`` trains it (positions stay those of the range itself).

    python benchmarks/val_position_bias.py [WEIGHTS] --cache cache/synthetic [--far-planes K]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.config import DepthConfig  # noqa: E402
from aacvp_cli.data.datasets import SampleConfig, load_scene_arrays, make_sample  # noqa: E402
from aacvp_cli.geometry.visibility import visible_count  # noqa: E402
from aacvp_cli.network.checkpoint import load_model  # noqa: E402
from aacvp_cli.scene.ranges import range_position  # noqa: E402
from aacvp_cli.training.train import sweep_far_end  # noqa: E402
from benchmarks.error_breakdown import bias_cells  # noqa: E402

EDGES = [-np.inf, 0.4, 0.6, 0.8, 0.9, np.inf]


def sample_positions(model, arrays: dict, ref: int, rng,
                     far_planes: float = 0.0) -> tuple[np.ndarray, ...]:
    """(true, predicted, seen) per ground-truth pixel of one validation sample."""
    cfg = SampleConfig(3, (160, 128), scale_jitter=1.0, colour_jitter=False)
    sample = make_sample(arrays, cfg, rng, ref)
    batch = {k: v[None] for k, v in sample.items()}
    depth_cfg = DepthConfig().for_network(model.config)
    far_end = sweep_far_end(batch["depth_min"], batch["depth_max"], depth_cfg.coarse_planes,
                            far_planes, bool(depth_cfg.inverse_depth))
    with torch.no_grad():
        out = model(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_min"],
                    far_end, levels=1, depth_config=depth_cfg)
    pred = out["depths"][0][0].numpy().astype(np.float64)
    gt = sample["depth"].numpy().astype(np.float64)
    lo, hi = float(sample["depth_min"]), float(sample["depth_max"])
    poses = sample["cam_from_world"].numpy().astype(np.float64)
    Ks = sample["K"].numpy().astype(np.float64)
    sources = [int(np.flatnonzero(np.all(np.isclose(arrays["cam_from_world"], p), (1, 2)))[0])
               for p in poses[1:]]
    seen = visible_count(gt, Ks[0], poses[0], [(arrays["depths"][s], arrays["K"][s],
                                                 arrays["cam_from_world"][s]) for s in sources])
    ok = gt > 0
    return range_position(gt, lo, hi)[ok], range_position(pred, lo, hi)[ok], seen[ok]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", type=Path, default=None)
    parser.add_argument("--cache", type=Path, default=Path("cache/synthetic"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--far-planes", type=float, default=0.0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    paths = sorted((args.cache / "val").glob("*.npz"))
    if not paths:
        raise SystemExit(f"no validation scenes under {args.cache / 'val'} (run aacvp train once)")
    model = load_model(args.weights).eval()
    rng = np.random.default_rng(0)
    parts = []
    for path in paths:
        arrays = load_scene_arrays(path)
        parts += [sample_positions(model, arrays, ref, rng, args.far_planes)
                  for ref in range(len(arrays["images"]))]
    true, pred, seen = (np.concatenate(p) for p in zip(*parts, strict=True))
    print(f"{len(paths)} validation scenes, {true.size:,} pixels with ground truth\n")
    print("| true position | pixels | share | median predicted | median predicted - true | "
          "within 0.02 |")
    print("|---|---|---:|---:|---:|---:|")
    for name, keep in (("all", np.ones_like(seen, dtype=bool)), ("seen by >= 1", seen >= 1)):
        for a, b in zip(EDGES[:-1], EDGES[1:], strict=True):
            m = keep & (true >= a) & (true < b)
            if m.any():
                print(f"| {a:g} to {b:g} | {name} | {m.sum() / keep.sum():.3f} | "
                      f"{bias_cells(true[m], pred[m])} |")


if __name__ == "__main__":
    main()
