"""Time the 3D U-Net of each level of a 640x480 view, with and without the CPU logits kernel.

    python benchmarks/bench_unet.py [--threads 2] [--repeats 5] [--precision fp32]

The regulariser of a prepared model (``prepare_for_inference``, random weights: the time does
not depend on them) on the cost volumes of the three levels of a 640x480 forward at the
default settings (G = 4 groups; coarse 50 planes at 120x160, then 8 residual planes at
240x320 and 480x640), in one process, the two routes of the last layer (3x3x3, 16 -> 1)
taking turns: ``cpu_kernels.conv3d_single`` and oneDNN. Prints the median seconds of each
and the largest difference between their logits.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from machine import cpu_flags, cpu_name  # noqa: E402

from aacvp_cli.network import cpu_kernels  # noqa: E402
from aacvp_cli.network.fast_inference import prepare_for_inference  # noqa: E402
from aacvp_cli.network.model import AACVPMVSNet  # noqa: E402

#: (planes, height, width) of the cost volumes of a 640x480 view at the default settings.
LEVELS = {"coarse 120x160": (50, 120, 160), "middle 240x320": (8, 240, 320),
          "finest 480x640": (8, 480, 640)}


def time_levels(precision: str, repeats: int) -> list[tuple[str, float, float, float]]:
    """Per level: (name, seconds with the kernel, seconds with oneDNN, max |difference|)."""
    model = prepare_for_inference(AACVPMVSNet().eval(), "cpu", precision)
    regularizer = model.regularizer
    kernel_route = cpu_kernels.conv3d_single_applicable
    rows = []
    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        for name, (d, h, w) in LEVELS.items():
            volume = torch.rand(1, model.config.groups, d, h, w, generator=gen)
            volume = volume.contiguous(memory_format=torch.channels_last_3d)
            seconds: dict[bool, list[float]] = {True: [], False: []}
            logits = {}
            for _ in range(repeats + 1):  # the first round warms both routes up
                for use_kernel in (True, False):
                    cpu_kernels.conv3d_single_applicable = (
                        kernel_route if use_kernel else (lambda *_: False))
                    start = time.perf_counter()
                    logits[use_kernel] = regularizer(volume)
                    seconds[use_kernel].append(time.perf_counter() - start)
            cpu_kernels.conv3d_single_applicable = kernel_route
            diff = float((logits[True] - logits[False]).abs().max())
            rows.append((name, statistics.median(seconds[True][1:]),
                         statistics.median(seconds[False][1:]), diff))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--precision", default="fp32", help="fp32 or bf16 (the kernel: fp32)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if cpu_kernels.load_kernel() is None:
        sys.exit("the CPU kernels cannot be built here: nothing to compare")
    rows = time_levels(args.precision, args.repeats)
    print(f"CPU: {cpu_name()} ({cpu_flags()}); {args.threads} threads; precision "
          f"{args.precision}; random weights; median of {args.repeats}, routes taking turns")
    print("| level (cost volume) | U-Net s, logits kernel | U-Net s, oneDNN logits | "
          "saved s | max abs logit difference |")
    print("|---|---|---|---|---|")
    for name, with_kernel, with_onednn, diff in rows:
        print(f"| {name} | {with_kernel:.3f} | {with_onednn:.3f} | "
              f"{with_onednn - with_kernel:.3f} | {diff:.1e} |")
    total_k = sum(r[1] for r in rows)
    total_o = sum(r[2] for r in rows)
    print(f"| all three | {total_k:.3f} | {total_o:.3f} | {total_o - total_k:.3f} | |")


if __name__ == "__main__":
    main()
