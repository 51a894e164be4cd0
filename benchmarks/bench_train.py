"""Seconds per training iteration on this machine, per precision and memory layout.

Run: ``python benchmarks/bench_train.py [--threads 2] [--steps 6] [--out FILE]``. Each variant
runs in its own subprocess: the session-10 control recipe's iteration (``aacvp train`` with
batch 4, 160x128, 3 views, 1 residual level, from the shipped weights, Adam) on a small cache
of clutter scenes generated once into ``cache/bench_train``, the median of ``--steps``
iterations after two warm-up steps. Variants: fp32 and (where the CPU runs it natively) bf16,
each in the memory layouts of ``aacvp train --layout``: ``ncdhw`` (PyTorch's default),
``volumes`` (NDHWC cost volumes, NCHW features) and ``all`` (NHWC features too). Prints a
markdown table with iterations and samples per hour; the header names the CPU and its bf16 /
AMX flags. ``--interleaved``: the layouts in one process instead, taking turns step by step
on the same batches (each layout's trainer draws the same samples), so that a machine whose
speed drifts affects all of them alike.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from datetime import date
from pathlib import Path

import torch
from machine import cpu_flags, cpu_name

from aacvp_cli.data.datasets import cache_scene
from aacvp_cli.network.checkpoint import DEFAULT_WEIGHTS
from aacvp_cli.network.fast_inference import bf16_native
from aacvp_cli.training.train import TrainConfig, Trainer

CACHE = Path("cache/bench_train")
SCENES = 6
BATCH = 4
LAYOUTS = ("ncdhw", "volumes", "all")


def bench_trainer(precision: str, layout: str = "auto", batch: int = BATCH, lr: float = 2.5e-4,
                  size: tuple[int, int] = (160, 128), cache: Path = CACHE) -> Trainer:
    """A trainer from the shipped weights on ``SCENES`` clutter scenes of ``size``, generated
    once into ``cache``; ready to step."""
    for seed in range(SCENES):
        cache_scene(cache, seed, 8, size)
    cfg = TrainConfig(out_dir=Path("/tmp/aacvp_bench_train"), cache_dir=cache,
                      iterations=10**6, batch_size=batch, lr=lr, size=size, precision=precision,
                      init_weights=DEFAULT_WEIGHTS, layout=layout)
    trainer = Trainer(cfg)
    trainer.refresh_scenes()
    return trainer


def case(precision: str, layout: str, steps: int) -> dict:
    """Median seconds of ``steps`` training iterations (after two warm-up iterations)."""
    trainer = bench_trainer(precision, layout)
    seconds = [trainer.step()["seconds"] for _ in range(steps + 2)][2:]
    return {"median": statistics.median(seconds), "min": min(seconds)}


def interleaved(precision: str, steps: int, adapt: bool = False) -> str:
    """The layouts' trainers stepping in turn; a markdown table of their medians. ``adapt``:
    ``aacvp adapt``'s step instead (batch 2, BatchNorm statistics frozen, lr 1e-4)."""
    from aacvp_cli.training.adapt import _freeze_batchnorm

    batch, lr = (2, 1e-4) if adapt else (BATCH, 2.5e-4)
    trainers = {}
    for layout in LAYOUTS:
        trainers[layout] = bench_trainer(precision, layout, batch, lr)
    seconds = {layout: [] for layout in LAYOUTS}
    for step in range(steps + 1):
        for layout, trainer in trainers.items():
            if adapt:
                _freeze_batchnorm(trainer.model)  # as adapt does before its steps
            took = trainer.step()["seconds"]
            if step:  # the first round warms up
                seconds[layout].append(took)
    what = "adapt's step (batch 2, frozen BatchNorm)" if adapt else f"batch {batch}"
    lines = [f"Interleaved, {precision}, {what}, median of {steps} turns after one warm-up "
             "turn:", "",
             "| layout | s / iteration (median) | fastest |", "|---|---|---|"]
    lines += [f"| {layout} | {statistics.median(s):.2f} | {min(s):.2f} |"
              for layout, s in seconds.items()]
    return "\n".join(lines) + "\n"


def run_case(precision: str, layout: str, threads: int, steps: int) -> dict:
    cmd = [sys.executable, __file__, "--case", f"{precision}:{layout}",
           "--threads", str(threads), "--steps", str(steps)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def report(threads: int, steps: int) -> str:
    precisions = ["fp32", "bf16"] if bf16_native("cpu") else ["fp32"]
    lines = [f"## Training iterations ({date.today()})", "",
             f"CPU: {cpu_name(fallback='unknown CPU')} ({cpu_flags()}), {threads} threads, "
             f"torch {torch.__version__}; load average {os.getloadavg()[0]:.1f} at the start. "
             f"Batch {BATCH}, 160x128, 3 views, 1 residual level; median of {steps} "
             "iterations after two warm-up ones.", "",
             "| precision | layout | s / iteration (median) | fastest | iterations / hour | "
             "samples / hour |", "|---|---|---|---|---|---|"]
    for precision in precisions:
        for layout in LAYOUTS:
            r = run_case(precision, layout, threads, steps)
            lines.append(f"| {precision} | {layout} | {r['median']:.2f} | {r['min']:.2f} | "
                         f"{3600 / r['median']:.0f} | {BATCH * 3600 / r['median']:.0f} |")
            print(lines[-1], flush=True)
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--case", help="internal: PRECISION:LAYOUT, prints its JSON")
    parser.add_argument("--interleaved", metavar="PRECISION",
                        help="the layouts taking turns in one process (fp32 or bf16)")
    parser.add_argument("--adapt", action="store_true",
                        help="with --interleaved: time aacvp adapt's step instead")
    parser.add_argument("--out", type=Path, help="also write the markdown table here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.case:
        precision, layout = args.case.split(":")
        print(json.dumps(case(precision, layout, args.steps)))
        return
    text = (interleaved(args.interleaved, args.steps, args.adapt) if args.interleaved
            else report(args.threads, args.steps))
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
