"""The one-sample overfit check for each recipe change, one at a time (prints a table).

Fresh weights, one fixed synthetic validation sample (seed 1,000,000, view 0, its 2 best
sources), Adam 1e-3, the sample twice per batch (the loss and gradients of the sample alone;
batch 1 before session 16), 150 iterations at 80x64 with 2 levels (as in the training issue).
Each row changes one thing from the shipped recipe; the first row is the recipe of sessions
1-5. ``AbsRel`` is on the very sample trained on, in train mode (batch statistics) and in eval
mode (running statistics, what inference uses).

    python benchmarks/bench_overfit.py [--iterations 150] [--size 80x64]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from aacvp_cli.config import NetworkConfig
from aacvp_cli.training.overfit import overfit_one_sample

ROWS = [
    ("sessions 1-5: 1 % blocks, range units, linear planes, shared norms",
     dict(gt_tolerance=0.01, loss_units="range",
          network=NetworkConfig(coarse_spacing="depth", level_norms=False))),
    ("shipped recipe: 5 % blocks, plane units, inverse planes, level norms", {}),
    ("  ... with 1 % blocks", dict(gt_tolerance=0.01)),
    ("  ... with range units", dict(loss_units="range")),
    ("  ... with relative units", dict(loss_units="relative")),
    ("  ... with linear planes", dict(network=NetworkConfig(coarse_spacing="depth"))),
    ("  ... with shared norms", dict(network=NetworkConfig(level_norms=False))),
    ("  ... plus the coarse planes' cross-entropy (weight 1)", dict(coarse_ce=1.0)),
    ("  ... ground truth only where a source sees the pixel", dict(min_visible=1)),
    ("  ... learned per-pixel source weights", dict(network=NetworkConfig(source_weights=True))),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--size", default="80x64")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--only", type=int, nargs="*", help="row numbers to run (default all)")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    print(f"{args.iterations} iterations, {args.size}, 3 views, 2 levels, precision "
          f"{args.precision}, {torch.get_num_threads()} threads")
    print("| recipe | first loss | lowest loss | AbsRel | within 1 % | eval AbsRel | "
          "eval within 1 % | s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for row, (name, change) in enumerate(ROWS):
            if args.only and row not in args.only:
                continue
            r = overfit_one_sample(Path(tmp), iterations=args.iterations, size=size,
                                   precision=args.precision, **change)
            print(f"| {name} | {r.losses[0]:.2f} | {min(r.losses):.3f} | {r.abs_rel:.4f} | "
                  f"{r.within_1pct:.3f} | {r.eval_abs_rel:.4f} | {r.eval_within_1pct:.3f} | "
                  f"{r.seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
