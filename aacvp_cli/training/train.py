"""The training loop: synthetic cache -> AACVP-MVSNet, with checkpoints, resume and validation.

Checkpoints (``last.pt`` every few minutes, ``best.pt`` on validation) use the network's
checkpoint format plus optimizer and loop state, so ``--resume`` continues exactly.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import logging
import math
import multiprocessing as mp
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.config import LEGACY_NETWORK, DepthConfig
from aacvp_cli.data.datasets import (
    CachedSceneDataset,
    SampleConfig,
    cache_scene,
    list_cached,
    load_scene_arrays,
    make_sample,
    missing_seeds,
)
from aacvp_cli.errors import AacvpError, InputError
from aacvp_cli.network.checkpoint import model_from_payload, read_checkpoint, save_checkpoint
from aacvp_cli.network.fast_inference import resolve_precision
from aacvp_cli.network.hypotheses import far_end_beyond
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.network.source_weights import initial_weighting_state
from aacvp_cli.training.config import TrainConfig, resolve_layout
from aacvp_cli.training.losses import (
    depth_metrics,
    ground_truth_pyramid,
    multilevel_loss,
    plane_classification_loss,
)
from aacvp_cli.training.photometric import self_supervised_loss

log = logging.getLogger(__name__)
VALIDATION_SEED = 1_000_000
#: The validation number ``best.pt`` is chosen by: the (scale-free) loss, the quantity trained.
#: AbsRel was used first; it swings with a few near pixels of large relative error, so it
#: picked iteration 500 over iterations with a 10 % lower loss and a better within-1 % share.
BEST_KEY = "loss"
#: Consecutive skipped (non-finite) steps after which training stops instead of spinning.
MAX_SKIPPED_STEPS = 25


def real_cache(cache_dir: Path) -> Path:
    """Where the sparse real projects of a cache live (not sampled as synthetic scenes)."""
    return Path(cache_dir) / "real"


def prepare_validation(cfg: TrainConfig) -> list[Path]:
    """Generate (once) the held-out validation scenes: seeds never used for training."""
    folder = Path(cfg.cache_dir) / "val"
    return [cache_scene(folder, VALIDATION_SEED + i, cfg.scene_views, cfg.size)
            for i in range(cfg.val_scenes)]


def collate(samples: list[dict[str, torch.Tensor]], device: torch.device) -> dict:
    return {k: torch.stack([s[k] for s in samples]).to(device) for k in samples[0]}


def sweep_far_end(depth_min: torch.Tensor, depth_max: torch.Tensor, planes: int,
                  extra: float, inverse: bool) -> torch.Tensor:
    """Per sample, the far end of the coarse sweep: ``far_end_beyond`` the range's far end by
    ``extra`` plane spacings (``depth_max`` itself when ``extra`` is 0). Shapes: (B,) -> (B,)."""
    if extra <= 0:
        return depth_max
    ends = [far_end_beyond(float(lo), float(hi), planes, extra, inverse)
            for lo, hi in zip(depth_min.tolist(), depth_max.tolist(), strict=True)]
    return torch.tensor(ends, dtype=depth_max.dtype, device=depth_max.device)


def run_batch(model: AACVPMVSNet, batch: dict, cfg: TrainConfig):
    """Forward one batch; returns the model output, the ground-truth pyramid, the loss and
    the per-level losses (finest first)."""
    depth_cfg = DepthConfig(coarse_planes=cfg.coarse_planes,
                            plane_motion=cfg.plane_motion).for_network(model.config)
    inverse = bool(depth_cfg.inverse_depth)
    far_end = sweep_far_end(batch["depth_min"], batch["depth_max"], depth_cfg.coarse_planes,
                            cfg.far_planes, inverse)
    out = model(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_min"],
                far_end, levels=cfg.levels, depth_config=depth_cfg)
    gt = ground_truth_pyramid(batch["depth"], batch.get("sparse"), cfg.levels, cfg.gt_tolerance)
    # The coarse loss's unit stays the default sweep's plane spacing: --coarse-planes changes
    # the sweep, not the weight of the coarse level in the loss.
    loss, parts = multilevel_loss(
        out["depths"], gt, batch["depth_min"], far_end, DepthConfig().coarse_planes,
        cfg.loss_units, out["hypotheses"], inverse)
    if cfg.coarse_ce > 0:
        ce = plane_classification_loss(out["probs"][-1], gt[-1], batch["depth_min"], far_end,
                                       inverse)
        loss = loss + cfg.coarse_ce * ce
    return out, gt, loss, parts


def batch_loss(model: AACVPMVSNet, batch: dict, cfg: TrainConfig, photometric: bool):
    """A training batch's loss as ``Trainer.step`` minimises it: :func:`run_batch`'s supervised
    loss plus, on ``photometric`` (real) batches, ``cfg.photometric`` times the photometric
    consistency with edge-aware smoothness. Returns the supervised loss, the total and the
    per-level losses (finest first)."""
    out, _, supervised, parts = run_batch(model, batch, cfg)
    loss = supervised
    if photometric:
        loss = loss + self_supervised_loss(batch, out["depths"][0], cfg.photometric,
                                           cfg.smoothness)
    return supervised, loss, parts


@torch.no_grad()
def validate(model: AACVPMVSNet, paths: list[Path], cfg: TrainConfig, device) -> dict:
    """Finest-level metrics over the validation scenes (eval mode, no jitter)."""
    model.eval()
    data = CachedSceneDataset(paths, SampleConfig(cfg.num_views, cfg.size), fixed_reference=True)
    sums: dict[str, float] = {}
    for i in range(len(data)):
        batch = collate([data[i]], device)
        out, gt, loss, _ = run_batch(model, batch, cfg)
        metrics = depth_metrics(out["depths"][0], gt[0], batch["depth_min"], batch["depth_max"])
        metrics["loss"] = float(loss)
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + v / len(data)
    model.train()
    return sums


class Trainer:
    """State of one run; ``step()`` does one iteration, ``save()`` a checkpoint."""

    def __init__(self, cfg: TrainConfig, resume: bool = False):
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        self.model = AACVPMVSNet(cfg.network).to(self.device).train()
        self.model.amp_dtype = resolve_precision(cfg.precision, self.device)
        self.model.set_layout(resolve_layout(cfg.layout, self.model.amp_dtype is None,
                                             self.device.type))
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        milestones = [int(f * cfg.iterations) for f in cfg.lr_milestones]
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones, gamma=cfg.lr_gamma)
        self.iteration, self.best = 0, float("inf")
        self.rng = np.random.default_rng(cfg.seed)
        self.train_paths: list[Path] = []
        self.real_paths: list[Path] = []
        self._real_arrays: dict[Path, dict] = {}  # a few projects: kept decompressed
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="prefetch")
        self._pending: Future | None = None
        self._next_rng_state: dict | None = None
        #: Iterations the ``--init`` weights had already been trained for (0 without).
        self.init_iterations = 0
        if resume and (Path(cfg.out_dir) / "last.pt").exists():
            self._load(Path(cfg.out_dir) / "last.pt")
        elif cfg.init_weights is not None:
            self._init_from(Path(cfg.init_weights))

    def _init_from(self, path: Path) -> None:
        """Warm start: the model weights of ``path``; optimizer, schedule and counter fresh.

        The weights may come from a network that differs only in ``coarse_spacing`` or
        ``level_norms`` (a file of the paper's layout): the residual levels' BatchNorm then
        starts as a copy of the shared one; a file without ``source_weights`` can start a run
        with them (their zero last layer makes the same plain mean at first).
        """
        payload = read_checkpoint(path)
        model = model_from_payload(payload, path, self.cfg.network)
        recipe = {key: getattr(self.cfg.network, key) for key in LEGACY_NETWORK}
        if not model.config.source_weights:  # a plain mean is where source weights start
            recipe["source_weights"] = self.cfg.network.source_weights
        if dataclasses.replace(model.config, **recipe) != self.cfg.network:
            raise InputError(f"--init {path} was trained with network {model.config.to_dict()}, "
                             "not the one this run trains; it cannot start this run.")
        state = model.state_dict()
        if self.cfg.network.level_norms and not model.config.level_norms:
            state.update({"residual_" + k: v for k, v in state.items()
                          if k.startswith("regularizer.")})
        if self.cfg.network.source_weights and not model.config.source_weights:
            # the new weighting keeps its zero last layer: the plain mean the file was made with
            state.update(initial_weighting_state(self.model))
        self.model.load_state_dict(state)
        self.init_iterations = int(payload.get("iteration") or 0) + int(
            payload.get("init_iterations") or 0)
        log.info("initialised from %s (%d iterations before this run)", path,
                 self.init_iterations)

    def _load(self, path: Path) -> None:
        payload = read_checkpoint(path)
        self.model.load_state_dict(payload["state_dict"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        self.iteration, self.best = payload["iteration"], payload["best"]
        if payload.get("best_key", "abs_rel") != BEST_KEY:  # chosen by another metric before
            self.best = float("inf")
        self.rng.bit_generator.state = payload["rng"]
        self.init_iterations = int(payload.get("init_iterations") or 0)
        log.info("resumed from %s at iteration %d", path, self.iteration)

    def save(self, name: str = "last.pt", metrics: dict | None = None) -> Path:
        path = Path(self.cfg.out_dir) / name
        save_checkpoint(path, self.model, {
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "iteration": self.iteration, "best": self.best, "best_key": BEST_KEY,
            "init_iterations": self.init_iterations,
            # the state the next (not yet used) batch is drawn from, so resume is exact
            "rng": self._next_rng_state if self._pending is not None
            else self.rng.bit_generator.state,
            "train_config": json.loads(self.cfg.to_json()), "metrics": metrics or {},
        })
        return path

    def refresh_scenes(self) -> int:
        """Re-list the training cache (a generator may still be adding scenes)."""
        self.train_paths = list_cached(self.cfg.cache_dir)
        self.real_paths = list_cached(real_cache(self.cfg.cache_dir))
        return len(self.train_paths)

    def _draw_scene(self, real: bool) -> dict:
        """The arrays of a random training scene (a real project when ``real``)."""
        if not real:
            path = self.train_paths[int(self.rng.integers(len(self.train_paths)))]
            return load_scene_arrays(path)
        path = self.real_paths[int(self.rng.integers(len(self.real_paths)))]
        if path not in self._real_arrays:
            self._real_arrays[path] = load_scene_arrays(path)
        return self._real_arrays[path]

    def draw_batch(self) -> tuple[list[dict], bool]:
        """The samples of one batch and whether they use the photometric loss (see ``step``).

        Runs in the prefetch thread while the previous step computes; it is the only user of
        ``self.rng`` then.
        """
        samples = []
        # The draw only happens with real projects, so synthetic-only runs keep their stream.
        real = bool(self.real_paths) and self.cfg.real_share > 0 and (
            self.rng.random() < self.cfg.real_share)
        photometric = real and self.cfg.photometric > 0
        # The photometric term needs each view's true brightness: no colour jitter or
        # relighting then.
        sample_cfg = SampleConfig(self.cfg.num_views, self.cfg.size,
                                  colour_jitter=not photometric,
                                  min_visible=self.cfg.min_visible,
                                  min_visible_from=self.cfg.min_visible_from,
                                  pose_noise=self.cfg.pose_noise,
                                  relight=0.0 if photometric else self.cfg.relight)
        while len(samples) < self.cfg.batch_size:
            try:
                samples.append(make_sample(self._draw_scene(real), sample_cfg, self.rng))
            except ValueError as exc:  # a damaged cache file: skip it, keep training
                log.warning("%s", exc)
        return samples, photometric

    def _prefetch(self) -> None:
        """Start drawing the next batch in the background (its rng state kept for ``save``)."""
        self._next_rng_state = copy.deepcopy(self.rng.bit_generator.state)
        self._pending = self._pool.submit(self.draw_batch)

    def step(self) -> dict:
        """One iteration on a random batch; returns loss, per-level losses, lr, seconds.

        The next batch is drawn (decompressed, cropped, jittered) in a thread while this one
        computes, so sample preparation leaves the critical path.
        """
        start = time.perf_counter()
        if self._pending is None:
            self._prefetch()
        samples, photometric = self._pending.result()
        self._prefetch()
        batch = collate(samples, self.device)
        _, loss, parts = batch_loss(self.model, batch, self.cfg, photometric)
        self.optimizer.zero_grad(set_to_none=True)
        if not loss.requires_grad:  # no ground truth in any crop (sparse points all outside)
            log.info("no ground truth in the batch at iteration %d: skipped", self.iteration)
            return self._result(float("nan"), parts, start)
        if not torch.isfinite(loss):  # never let one bad batch poison the weights
            log.warning("non-finite loss at iteration %d: batch skipped", self.iteration)
            return self._result(float("nan"), parts, start)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        if not torch.isfinite(norm):  # a rare non-finite gradient: skip the update
            log.warning("non-finite gradient at iteration %d: update skipped", self.iteration)
            self.optimizer.zero_grad(set_to_none=True)
            return self._result(float("nan"), parts, start)
        self.optimizer.step()
        self.scheduler.step()
        self.iteration += 1
        return self._result(loss.item(), parts, start)

    def _result(self, loss: float, parts, start: float) -> dict:
        """What :meth:`step` returns (``loss`` NaN: the step was skipped)."""
        return {"iteration": self.iteration, "loss": loss, "levels": parts,
                "lr": self.scheduler.get_last_lr()[0], "seconds": time.perf_counter() - start}


def append_csv(path: Path, row: dict) -> None:
    """Append one row to the training log (header written with the first row)."""
    new = not path.exists()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def fill_cache(cache: Path, seeds: range | list[int], views: int, size: tuple[int, int],
               family: str = "clutter") -> None:
    """Generate every missing scene of ``seeds`` (run in a background process)."""
    torch.set_num_threads(1)
    for seed in seeds:
        cache_scene(cache, seed, views, size, family)


def _fill_families(cache: Path, todo: list[tuple[str, list[int]]], views: int,
                   size: tuple[int, int]) -> None:
    for family, seeds in todo:
        fill_cache(cache, seeds, views, size, family)


def start_generator(cfg: TrainConfig) -> mp.Process | None:
    """Start filling the training cache in the background when scenes are missing."""
    wanted = (("clutter", cfg.train_scenes), ("object", cfg.object_scenes),
              ("facade", cfg.facade_scenes))
    todo = [(family, missing_seeds(cfg.cache_dir, range(count), family))
            for family, count in wanted]
    todo = [(family, seeds) for family, seeds in todo if seeds]
    if not todo:
        return None
    process = mp.get_context("spawn").Process(
        target=_fill_families, daemon=True,
        args=(Path(cfg.cache_dir), todo, cfg.scene_views, cfg.size))
    process.start()
    return process


def train(cfg: TrainConfig, resume: bool = False,
          on_step: Callable[[dict], None] | None = None, min_scenes: int = 8) -> Path:
    """Run (or continue) training to ``cfg.iterations``; returns the path of ``best.pt``.

    Missing training scenes are generated by a background process while training runs;
    Ctrl-C saves ``last.pt`` before stopping, so ``--resume`` loses nothing.
    """
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_config.json").write_text(cfg.to_json())
    torch.manual_seed(cfg.seed)
    val_paths = prepare_validation(cfg)
    trainer = Trainer(cfg, resume)
    generator = start_generator(cfg)
    previous = _stop_on_sigterm()
    try:
        _loop(trainer, cfg, val_paths, on_step, min_scenes)
    except KeyboardInterrupt:
        trainer.save()
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if generator is not None and generator.is_alive():
            generator.terminate()
    return out / "best.pt"


def _stop_on_sigterm():
    """Make SIGTERM stop training like Ctrl-C (``last.pt`` saved); returns the old handler.

    A run started in the background (``nohup aacvp train ... &``) ignores SIGINT, so ``kill``
    (SIGTERM) is how it is stopped. None when not in the main thread (no handler installed).
    """
    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, interrupt)


def _loop(trainer: Trainer, cfg: TrainConfig, val_paths: list[Path],
          on_step: Callable[[dict], None] | None, min_scenes: int) -> None:
    out = Path(cfg.out_dir)
    while trainer.refresh_scenes() < max(1, min(min_scenes, cfg.train_scenes)):
        log.info("waiting for the scene cache (%d scenes)", len(trainer.train_paths))
        time.sleep(10)
    last_save = started = time.monotonic()
    skipped = 0
    while trainer.iteration < cfg.iterations:
        if cfg.max_minutes is not None and time.monotonic() - started > 60 * cfg.max_minutes:
            log.info("--max-minutes reached at iteration %d", trainer.iteration)
            break
        info = trainer.step()
        append_csv(out / "train_log.csv", {"iteration": info["iteration"], "kind": "train",
                   "loss": info["loss"], "lr": info["lr"], "seconds": info["seconds"],
                   "abs_rel": "", "within_1pct": "", "scenes": len(trainer.train_paths)})
        updated = math.isfinite(info["loss"])
        skipped = 0 if updated else skipped + 1
        if skipped >= MAX_SKIPPED_STEPS:
            trainer.save()
            raise AacvpError(
                f"{skipped} training steps in a row had a non-finite loss or gradient "
                f"(iteration {trainer.iteration}); try --precision fp32 or a lower --lr.")
        if updated and (trainer.iteration % cfg.val_every == 0
                        or trainer.iteration == cfg.iterations):
            metrics = validate(trainer.model, val_paths, cfg, trainer.device)
            info["val"] = metrics
            append_csv(out / "train_log.csv", {"iteration": trainer.iteration, "kind": "val",
                       "loss": metrics["loss"], "lr": info["lr"], "seconds": "",
                       "abs_rel": metrics["abs_rel"], "within_1pct": metrics["within_1pct"],
                       "scenes": len(trainer.train_paths)})
            if cfg.keep_checkpoints:
                trainer.save(f"iter_{trainer.iteration:06d}.pt", metrics)
            if metrics[BEST_KEY] < trainer.best:
                trainer.best = metrics[BEST_KEY]
                trainer.save("best.pt", metrics)
            trainer.refresh_scenes()
        if time.monotonic() - last_save > 60 * cfg.checkpoint_minutes:
            trainer.save()
            last_save = time.monotonic()
        if on_step:
            on_step(info)
    trainer.save()
