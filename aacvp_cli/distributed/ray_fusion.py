"""Fusion by clusters on Ray (``aacvp fuse --ray``, ``aacvp reconstruct --ray``).

:func:`aacvp_cli.fusion.clusters.fuse_by_clusters` cuts the references into clusters, and each
cluster's fusion runs here as one Ray task (``num_cpus=cpus_per_worker``) reading the depth
maps from the run folder and writing its part files there; the driver merges the parts. The
run folder must be on storage every worker sees.
"""

from __future__ import annotations

import math
from pathlib import Path

from aacvp_cli.config import FusionConfig
from aacvp_cli.distributed.ray_depth import RayOptions, start_ray, worker_count

#: References per cluster at most (more clusters than workers on large projects keeps each
#: task's part files and the merge's working set small).
MAX_REFS_PER_CLUSTER = 500


def _fuse_part(task: dict):
    import torch

    from aacvp_cli.allocator import keep_freed_memory
    from aacvp_cli.fusion.fuse import run_fusion

    torch.set_num_threads(max(1, int(task.pop("threads"))))
    keep_freed_memory()
    return run_fusion(**task)


def fuse_on_ray(project: Path, out_dir: Path, config: FusionConfig, options: RayOptions, *,
                images: Path | None = None, device: str = "cpu", cloud: Path | None = None,
                scene=None, references: int | None = None):
    """Fuse the run in ``out_dir`` by clusters, one Ray task per cluster; returns the merged
    ``FusionResult``. ``references``: how many references there are (sizes the clusters)."""
    from aacvp_cli.fusion.clusters import fuse_by_clusters

    ray = start_ray(options)
    workers = worker_count(ray, options)
    count = max(workers, math.ceil((references or 0) / MAX_REFS_PER_CLUSTER))
    remote = ray.remote(num_cpus=options.cpus_per_worker,
                        num_gpus=options.gpus_per_worker or None)(_fuse_part)

    def run_parts(tasks: list[dict], run_fusion) -> list:
        threads = options.cpus_per_worker
        return ray.get([remote.remote({**task, "threads": threads}) for task in tasks])

    return fuse_by_clusters(project, out_dir, config, count, images=images, device=device,
                            cloud=cloud, scene=scene, run_parts=run_parts)
