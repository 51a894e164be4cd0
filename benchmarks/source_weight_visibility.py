"""Do learned source weights follow visibility? (prints a table)

For held-out synthetic validation scenes (the training run's validation seeds, never trained
on), the reference (view 0) and its ``--sources`` best sources at the cache's size go through
a ``--source-weights`` network at 1 level; at the finest level each source's weight logit per
reference pixel is read from the network and compared with the truth of whether that source
sees the pixel (``geometry/visibility.py``, from the true depth of every view). Reported on
the pixels some but not all sources see (the only ones where weighting can matter):

- share: the mean normalised weight of a source that sees the pixel, and of one that does
  not (the plain mean gives both 1 / sources);
- AUC: the chance that, at one pixel, a seeing source has a larger logit than a non-seeing
  one (0.5: weights ignore visibility).

    python benchmarks/source_weight_visibility.py runs/s11w/iter_000750.pt [--scenes 16]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.data.datasets import SampleConfig, cache_scene, load_scene_arrays, make_sample
from aacvp_cli.geometry.visibility import seen_by
from aacvp_cli.network.checkpoint import load_model
from aacvp_cli.training.train import VALIDATION_SEED, collate


def scene_logits(model, arrays: dict, sources: int, size: tuple[int, int]):
    """(S, H, W) logits of the finest level and (S, H, W) bool: source s sees the pixel."""
    cfg = SampleConfig(sources + 1, size, scale_jitter=1.0, colour_jitter=False,
                       source_pool=sources)
    sample = make_sample(arrays, cfg, np.random.default_rng(0), ref=0)
    poses = arrays["cam_from_world"]
    picked = [int(np.argmin([np.abs(p - q).sum() for p in poses]))
              for q in sample["cam_from_world"][1:].numpy()]
    calls: list[torch.Tensor] = []
    hook = model.source_weighting.register_forward_hook(
        lambda module, args, out: calls.append(out[0, 0, 0].float()))
    with torch.no_grad():
        batch = collate([sample], "cpu")
        model(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_min"],
              batch["depth_max"], levels=1)
    hook.remove()
    logits = torch.stack(calls[-sources:]).numpy()  # the finest level's calls, source order
    depth = sample["depth"].numpy()
    K = sample["K"][0].numpy()
    seen = np.stack([seen_by(depth, K, poses[0], arrays["depths"][s], arrays["K"][s], poses[s])
                     for s in picked])
    return logits, seen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", type=Path)
    parser.add_argument("--cache", type=Path, default=Path("cache/synthetic"))
    parser.add_argument("--scenes", type=int, default=16)
    parser.add_argument("--sources", type=int, default=4)
    parser.add_argument("--size", default="160x128")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    model = load_model(args.weights).eval()
    if model.source_weighting is None:
        raise SystemExit(f"{args.weights} has no source weights (train with --source-weights)")
    seen_share, unseen_share, wins, pairs, pixels = [], [], 0.0, 0, 0
    for i in range(args.scenes):
        path = cache_scene(args.cache / "val", VALIDATION_SEED + i, 8, size)  # run's own
        arrays = load_scene_arrays(path)
        logits, seen = scene_logits(model, arrays, args.sources, size)
        count = seen.sum(0)
        mixed = (count > 0) & (count < args.sources)
        weights = np.exp(logits - logits.max(0, keepdims=True))
        weights /= weights.sum(0, keepdims=True)
        seen_share.append(weights[seen & mixed[None]])
        unseen_share.append(weights[~seen & mixed[None]])
        for y, x in zip(*np.nonzero(mixed), strict=True):
            hit, miss = logits[seen[:, y, x], y, x], logits[~seen[:, y, x], y, x]
            wins += ((hit[:, None] > miss[None]) + 0.5 * (hit[:, None] == miss[None])).sum()
            pairs += hit.size * miss.size
        pixels += int(mixed.sum())
    print(f"{args.weights}, {args.scenes} validation scenes at {args.size}, "
          f"{args.sources} sources, finest level")
    print("| pixels seen by some, not all | weight of a seeing source | of a non-seeing one | "
          "uniform | AUC |")
    print("|---:|---:|---:|---:|---:|")
    print(f"| {pixels} | {np.concatenate(seen_share).mean():.3f} | "
          f"{np.concatenate(unseen_share).mean():.3f} | {1 / args.sources:.3f} | "
          f"{wins / max(pairs, 1):.3f} |")


if __name__ == "__main__":
    main()
