"""What keeping freed memory (``aacvp_cli/allocator.py``) does to speed, page faults and memory.

Run: ``python benchmarks/bench_allocator.py [--threads 2] [--rounds 2] [--steps 4] [--out FILE]``.
Every case runs in its own subprocess, once with glibc's own policy (``AACVP_MALLOC=system``)
and once with the tool's (freed blocks kept for reuse), the two taking turns round by round
(the order flips each round) so that a machine whose speed drifts affects both alike. Cases:

- ``train``: ``aacvp train``'s iteration from the shipped weights (Adam, 3 views, one residual
  level, the precision ``--precision auto`` picks), 160 x 128 at batch 4 and 320 x 256 at batch
  2, on small caches of clutter scenes generated once under ``cache/``; median of ``--steps``
  iterations after two warm-up iterations;
- ``view``: one view of ``bench_network.py`` (1 reference + 4 sources, random weights) at 640 x
  480 and 1600 x 1200, cold (features inside) and warm (features cached).

Per case: seconds, minor page faults per second, the kernel's share of the process's CPU time
and its peak RSS. The header names the CPU and its bf16 / AMX flags.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

from machine import cpu_flags, cpu_name

POLICIES = ("system", "keep")
TRAIN_CASES = {"train:160x128:4": ((160, 128), 4, Path("cache/bench_train")),
               "train:320x256:2": ((320, 256), 2, Path("cache/bench_train320"))}
VIEW_CASES = ("view:640x480", "view:1600x1200")


def usage() -> dict:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"faults": ru.ru_minflt, "user": ru.ru_utime, "system": ru.ru_stime,
            "peak_mb": ru.ru_maxrss / 1024}


def train_case(name: str, steps: int) -> dict:
    import torch
    from bench_train import bench_trainer

    size, batch, cache = TRAIN_CASES[name]
    trainer = bench_trainer("auto", batch=batch, size=size, cache=cache)
    for _ in range(2):
        trainer.step()
    before, start = usage(), time.perf_counter()
    seconds = [trainer.step()["seconds"] for _ in range(steps)]
    wall, after = time.perf_counter() - start, usage()
    precision = "bf16" if trainer.model.amp_dtype == torch.bfloat16 else "fp32"
    return {"seconds": statistics.median(seconds), "precision": precision,
            **_rates(before, after, wall), "peak_mb": after["peak_mb"],
            "threads": torch.get_num_threads()}


def view_case(name: str) -> dict:
    from bench_network import case_view

    from aacvp_cli.network.fast_inference import bf16_native

    precision = "bf16" if bf16_native("cpu") else "fp32"
    before, start = usage(), time.perf_counter()
    out = case_view(name.split(":")[1], precision)
    wall, after = time.perf_counter() - start, usage()
    return {"cold": out["cold"], "warm": out["warm"], "precision": precision,
            **_rates(before, after, wall), "peak_mb": after["peak_mb"]}


def _rates(before: dict, after: dict, wall: float) -> dict:
    cpu = (after["user"] - before["user"]) + (after["system"] - before["system"])
    return {"faults_per_s": (after["faults"] - before["faults"]) / wall,
            "kernel_share": (after["system"] - before["system"]) / cpu if cpu else 0.0}


def run_case(name: str, policy: str, threads: int, steps: int) -> dict:
    cmd = [sys.executable, __file__, "--case", name, "--threads", str(threads),
           "--steps", str(steps)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True,
                          env={**os.environ, "AACVP_MALLOC": policy})
    return json.loads(done.stdout.strip().splitlines()[-1])


def report(threads: int, rounds: int, steps: int) -> str:
    results: dict[tuple[str, str], list[dict]] = {}
    for round_index in range(rounds):
        order = POLICIES if round_index % 2 == 0 else POLICIES[::-1]
        for name in (*TRAIN_CASES, *VIEW_CASES):
            for policy in order:
                results.setdefault((name, policy), []).append(
                    run_case(name, policy, threads, steps))
                print(f"done {name} {policy} round {round_index + 1}", file=sys.stderr)
    lines = [f"# Freed memory kept or returned ({date.today()})", "",
             f"- CPU: {cpu_name()} ({cpu_flags()}), {threads} threads, "
             f"{rounds} rounds taking turns; `system`: glibc's policy "
             "(`AACVP_MALLOC=system`), `keep`: the tool's (`aacvp_cli/allocator.py`)", "",
             "| case | policy | seconds (median of rounds) | each round | minor faults / s "
             "| kernel share of CPU time | peak RSS MB |", "|---|---|---|---|---|---|---|"]
    for (name, policy), runs in results.items():
        key = "seconds" if name.startswith("train") else "cold"
        label = f"{name} ({runs[0]['precision']}" + (
            ", s / iteration)" if name.startswith("train") else ", cold s / view)")
        each = " / ".join(f"{r[key]:.2f}" for r in runs)
        lines.append(
            f"| {label} | {policy} | {statistics.median(r[key] for r in runs):.2f} | {each} "
            f"| {statistics.median(r['faults_per_s'] for r in runs):,.0f} "
            f"| {statistics.median(r['kernel_share'] for r in runs):.0%} "
            f"| {max(r['peak_mb'] for r in runs):,.0f} |")
        if name.startswith("view"):
            warm = " / ".join(f"{r['warm']:.2f}" for r in runs)
            lines.append(f"| {name} (warm s / view) | {policy} "
                         f"| {statistics.median(r['warm'] for r in runs):.2f} | {warm} "
                         "| | | |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--case", help="internal: one case in this process, prints its JSON")
    parser.add_argument("--out", type=Path, help="also write the markdown table here")
    args = parser.parse_args()
    if args.case:
        import torch

        from aacvp_cli.allocator import keep_freed_memory

        kept = keep_freed_memory()
        torch.set_num_threads(args.threads)
        result = (train_case(args.case, args.steps) if args.case.startswith("train")
                  else view_case(args.case))
        print(json.dumps({**result, "kept": kept}))
        return
    table = report(args.threads, args.rounds, args.steps)
    print(table)
    if args.out:
        args.out.write_text(table)


if __name__ == "__main__":
    main()
