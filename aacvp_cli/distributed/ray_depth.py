"""The depth stage on a Ray cluster (``aacvp reconstruct --ray``).

The driver plans the run as the single-process path does (``views.json``, ``run.json``'s
header, which references are finished), orders the rest so that references sharing images
follow each other (:func:`aacvp_cli.inference.cache.neighbour_order`), cuts that order into
chunks and hands them to Ray Data (``map_batches`` over :class:`DepthWorker`, an actor per
worker that loads the weights and the project once and keeps its feature cache between the
chunks it gets). A row is a chunk of reference indices, never pixels. Workers write the depth,
confidence and preview files themselves, atomically, into the run folder, which must be on
storage every worker sees; only the driver writes ``run.json``, as each result comes back, so
a worker lost mid-reference leaves no record of that reference and a rerun redoes it.

Ray is optional (``pip install 'aacvp[ray]'``); nothing imports it unless ``--ray`` is given.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from aacvp_cli.errors import InputError

log = logging.getLogger(__name__)

#: Chunks per worker: enough to balance uneven references, few enough to share features.
CHUNKS_PER_WORKER = 4
INSTALL_HINT = "pip install 'aacvp[ray]'"


@dataclass(frozen=True)
class RayOptions:
    """Where and how wide the depth stage runs on Ray.

    address: None starts a local Ray on this machine; ``auto`` or ``ray://host:port`` joins a
    running cluster. workers: actors (None: one per ``cpus_per_worker`` CPUs, or per GPU).
    """

    address: str | None = None
    workers: int | None = None
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0

    def __post_init__(self):
        if self.workers is not None and self.workers < 1:
            raise InputError(f"--workers must be at least 1, not {self.workers}.")
        if not self.cpus_per_worker > 0:
            raise InputError(f"--cpus-per-worker must be positive, not {self.cpus_per_worker}.")
        if self.gpus_per_worker < 0:
            raise InputError(f"--gpus-per-worker must be 0 or more, not {self.gpus_per_worker}.")


def require_ray():
    """The ``ray`` module, or ``InputError`` saying how to install it."""
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        raise InputError(f"--ray needs Ray, which is not installed: {INSTALL_HINT}.") from None
    return ray


def start_ray(options: RayOptions):
    """Connect to the cluster of ``options.address`` or start a local Ray (once per process)."""
    ray = require_ray()
    if not ray.is_initialized():
        try:
            ray.init(address=options.address, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = options.address or "a local Ray"
            raise InputError(f"Could not start or join {where}: {exc}") from None
        ray.data.DataContext.get_current().enable_progress_bars = False
    return ray


def worker_count(ray, options: RayOptions) -> int:
    """``options.workers``, or as many as the cluster's CPUs (GPUs) allow, at least 1."""
    if options.workers is not None:
        return options.workers
    resources = ray.cluster_resources()
    if options.gpus_per_worker > 0:
        return max(1, int(resources.get("GPU", 0) // options.gpus_per_worker))
    return max(1, int(resources.get("CPU", 1) // options.cpus_per_worker))


def chunks(order: list[int], workers: int) -> list[list[int]]:
    """Consecutive pieces of ``order`` (references sharing images stay together), about
    ``CHUNKS_PER_WORKER`` per worker."""
    if not order:
        return []
    size = max(1, math.ceil(len(order) / (workers * CHUNKS_PER_WORKER)))
    return [order[start:start + size] for start in range(0, len(order), size)]


class _Collector:
    """Stands in for ``RunRecord`` inside a worker: collects the results for the driver, which
    alone writes ``run.json``."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def finished_with(self, name: str, digest: str) -> bool:
        return False  # the driver only sends references that are not finished

    def finish_reference(self, name: str, info: dict) -> None:
        self.rows.append({"name": name, "status": "done", "info": info})

    def fail_reference(self, name: str, message: str) -> None:
        self.rows.append({"name": name, "status": "failed", "message": message})


class DepthWorker:
    """A Ray actor: loads the project, the plan and the weights once, then depth-maps the
    chunks of reference indices it is given (one chunk per batch row)."""

    def __init__(self, project: str, images: str, out_dir: str, weights: str, config,
                 levels: int, digest: str, bad_images: dict[int, str]):
        self.error: str | None = None
        try:
            self._setup(project, images, out_dir, weights, config, levels, digest, bad_images)
        except Exception as exc:  # noqa: BLE001 - reported per reference, not as a hang
            self.error = (f"a Ray worker could not open the run ({exc}); the project and the "
                          f"run folder {out_dir} must be on storage every worker sees")

    def _setup(self, project, images, out_dir, weights, config, levels, digest, bad_images):
        from aacvp_cli.allocator import keep_freed_memory
        from aacvp_cli.inference.engine import load_inference_model, resolve_device, set_threads
        from aacvp_cli.inference.runner import DepthRunner, RunContext
        from aacvp_cli.io.layout import OutputLayout
        from aacvp_cli.io.views_json import read_views_json
        from aacvp_cli.scene.colmap import load_scene

        layout = OutputLayout(Path(out_dir))
        if not layout.views_json.is_file():
            raise InputError(f"no {layout.views_json} here")
        scene = load_scene(Path(project), images=Path(images), out_dir=layout.root,
                           check_images=False)
        self.entries = {e.name: e for e in read_views_json(layout.views_json).references}
        set_threads(config.threads)
        keep_freed_memory()
        device = resolve_device(config.device)
        model = load_inference_model(Path(weights), device, config.precision)
        self.collector = _Collector()
        ctx = RunContext(scene, layout, model, device, config, levels, digest, self.collector)
        self.runner = DepthRunner(ctx, None)
        self.runner.bad_images.update({int(k): v for k, v in bad_images.items()})
        self.scene = scene

    def __call__(self, batch: dict) -> dict:
        from aacvp_cli.inference.runner import RunSummary

        results = []
        for text in batch["refs"]:
            indices = json.loads(str(text))
            names = [self.scene.views[i].name for i in indices] if self.error is None else []
            if self.error is not None:
                results += [{"index": i, "status": "failed", "message": self.error}
                            for i in indices]
                continue
            self.collector.rows = []
            summary = RunSummary(out_dir=self.runner.ctx.layout.root)
            self.runner.run(indices, [self.entries[n] for n in names], True, summary)
            by_name = {row["name"]: row for row in self.collector.rows}
            for index, name in zip(indices, names, strict=True):
                row = by_name.get(name, {"status": "failed", "message": "no result"})
                row["index"] = index
                row["input_failure"] = name in summary.input_failures
                results.append(row)
        worker = f"{os.uname().nodename}:{os.getpid()}"
        return {"result": [json.dumps({**r, "worker": worker}) for r in results]}


def run_on_ray(ctx, plan, bad_images: dict[int, str], options: RayOptions, overwrite: bool,
               summary, progress: Callable) -> None:
    """The depth stage of ``plan`` on Ray, filling ``summary`` and ``ctx.record`` as results
    come back (see the module docstring)."""
    from aacvp_cli.inference.cache import neighbour_order
    from aacvp_cli.inference.runner import ProgressEvent, already_done

    ray = start_ray(options)
    todo = []
    for index, entry in zip(plan.indices, plan.entries, strict=True):
        if not overwrite and already_done(ctx, entry):
            summary.skipped.append(entry.name)
            progress(ProgressEvent("skipped", entry.name))
        else:
            todo.append((index, entry))
    if not todo:
        return
    index_of = {v.image_id: i for i, v in enumerate(ctx.scene.views)}
    groups = [[i, *(index_of[s.image_id] for s in e.sources)] for i, e in todo]
    order = [todo[position][0] for position in neighbour_order(groups)]
    workers = min(worker_count(ray, options), len(order))
    pieces = chunks(order, workers)
    config = dataclasses.replace(ctx.config, threads=max(1, int(options.cpus_per_worker)),
                                 device="cuda" if options.gpus_per_worker else "cpu")
    dataset = ray.data.from_items([{"refs": json.dumps(p)} for p in pieces],
                                  override_num_blocks=len(pieces))
    results = dataset.map_batches(
        DepthWorker, batch_size=1, concurrency=workers, num_cpus=options.cpus_per_worker,
        num_gpus=options.gpus_per_worker or None,
        fn_constructor_kwargs={
            # the pinhole model actually used (undistorted when needed) and its images
            "project": str(Path(ctx.scene.model_dir).resolve()),
            "images": str(Path(ctx.scene.image_dir).resolve()),
            "out_dir": str(ctx.layout.root.resolve()),
            "weights": str(Path(ctx.record.data["weights"]).resolve()),
            "config": config, "levels": ctx.levels, "digest": ctx.digest,
            "bad_images": {int(k): v for k, v in bad_images.items()}})
    names = {i: ctx.scene.views[i].name for i in order}
    started = time.perf_counter()
    per_worker: dict[str, int] = {}
    for row in results.iter_rows():
        result = json.loads(row["result"])
        name = names[result["index"]]
        worker = result.get("worker", "?")
        per_worker[worker] = per_worker.get(worker, 0) + 1
        if result["status"] == "done":
            info = result["info"]
            ctx.record.finish_reference(name, info)
            summary.done.append(name)
            summary.seconds[name] = info["seconds"]
            summary.written.extend(ctx.layout.root / p for p in info["paths"])
            elapsed = max(time.perf_counter() - started, 1e-9)
            rates = ", ".join(f"{60 * n / elapsed:.1f}" for n in per_worker.values())
            progress(ProgressEvent("done", name, seconds=info["seconds"],
                                   message=f"{len(per_worker)} workers: {rates} views/min"))
        else:
            summary.failed[name] = result["message"]
            if result.get("input_failure"):
                summary.input_failures.add(name)
            ctx.record.fail_reference(name, result["message"])
            progress(ProgressEvent("failed", name, message=result["message"]))
    summary.cluster = {"ray_address": options.address or "local", "workers": workers,
                       "chunks": len(pieces), "references_per_worker": per_worker,
                       "wall_seconds": round(time.perf_counter() - started, 2)}
    unseen = [f for f in summary.failed.values() if "storage every worker sees" in f]
    if unseen and len(unseen) == len(order):
        raise InputError(unseen[0][0].upper() + unseen[0][1:] + ".")
