"""The depth stage on a local Ray against the single-process run, on one machine.

    python benchmarks/bench_ray.py [--project ../shared/data/temple_ring] [--refs 12]
        [--workers 2]

Times ``reconstruct --no-fuse`` on the first ``--refs`` references in-process (torch threads =
the machine's cores) and with ``--ray --workers W`` (one torch thread each, so both use the same
cores), then with one Ray worker of all cores (the pure overhead of going through Ray), checks
the depth maps agree, and prints a Markdown table with the per-reference overhead.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(HERE))

from machine import cpu_name  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--project", type=Path,
                        default=REPO.parent / "shared" / "data" / "temple_ring")
    parser.add_argument("--refs", type=int, default=12)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    import ray

    from aacvp_cli.config import InferenceConfig
    from aacvp_cli.distributed.ray_depth import RayOptions
    from aacvp_cli.io.pfm import read_pfm
    from aacvp_cli.pipeline import reconstruct
    from aacvp_cli.scene.colmap import load_scene

    cores = os.cpu_count() or 1
    names = [v.name for v in load_scene(args.project, check_images=False).views][: args.refs]
    started = time.perf_counter()
    ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    startup = time.perf_counter() - started
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [("single process", cores, None),
                 (f"Ray, {args.workers} workers x 1 thread", 1,
                  RayOptions(workers=args.workers, cpus_per_worker=1)),
                 (f"Ray, 1 worker x {cores} threads", cores,
                  RayOptions(workers=1, cpus_per_worker=cores))]
        for label, threads, cluster in cases:
            out = Path(tmp) / label.replace(" ", "_").replace(",", "")
            config = InferenceConfig(device="cpu", threads=threads)
            start = time.perf_counter()
            result = reconstruct(args.project, out, refs=names, config=config,
                                 fuse_cloud=False, cluster=cluster)
            wall = time.perf_counter() - start
            assert len(result.depth.done) == len(names), result.depth.failed
            rows.append((label, wall, out))
        base = {n: read_pfm(rows[0][2] / "depth" / f"{n}.pfm") for n in names}
        agree = [max(float(np.max(np.abs(read_pfm(out / "depth" / f"{n}.pfm") - base[n])
                                  / np.maximum(base[n], 1e-9))) for n in names)
                 for _, _, out in rows]
    print(f"CPU: {cpu_name()}, {cores} cores; {args.project.name}, {len(names)} references; "
          f"local Ray started in {startup:.1f} s (not in the times below)")
    print("| run | wall s | s per reference | vs single | largest relative depth difference |")
    print("|---|---|---|---|---|")
    for (label, wall, _), diff in zip(rows, agree, strict=True):
        print(f"| {label} | {wall:.1f} | {wall / len(names):.2f} | {wall / rows[0][1]:.2f}x | "
              f"{diff:.1e} |")
    overhead = (rows[2][1] - rows[0][1]) / len(names)
    print(f"\nper-reference overhead of Ray (1 worker with all cores against in-process): "
          f"{overhead:+.2f} s")
    ray.shutdown()


if __name__ == "__main__":
    main()
