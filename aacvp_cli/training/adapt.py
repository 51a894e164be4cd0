"""``aacvp adapt``: fine-tune the network on one project's own photographs, without labels.

1. A seeded random share of the project's sparse points (``held_out``, default 10 %) is set
   aside before anything else: no loss ever sees them.
2. The remaining reliable points (tracks of 3+ images, low reprojection error) give metric
   depth at their pixels (``data.sparse_projects``), or with ``pseudo_labels`` the project's
   fused, filtered depth supervises densely instead (``data.pseudo_labels``: self-training;
   the held-out points are still never used); the images give photometric consistency of
   the warped sources and edge-aware smoothness (``training.photometric``).
3. Training crops of the project's images (no colour jitter: the photometric term needs the
   real brightness) run for a time budget; BatchNorm keeps its running statistics (batches
   of one project are too small and too alike to re-estimate them).
4. Every ``val_every`` steps and at the end, the held-out points score the depth maps of a
   fixed set of references (at the cache resolution, the full views and their best sources):
   the share within 1 % relative depth. The best state is kept; ``adapted.pt`` is written
   only when it beats the score before training, and the record says so either way.
5. At each validation and on Ctrl-C the whole state (weights, optimizer, random stream, best
   state, history, time spent) goes to ``adapt_state.pt``; ``resume=True`` continues from it
   until the time spent in all runs reaches ``minutes``.

Convention: COLMAP pixels throughout (see ``data.sparse_projects``).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.config import DepthConfig
from aacvp_cli.data.datasets import SampleConfig, make_sample
from aacvp_cli.data.pseudo_labels import with_pseudo_labels
from aacvp_cli.data.sparse_projects import held_out_split, sparse_project_arrays
from aacvp_cli.errors import InputError
from aacvp_cli.inference.images import auto_levels
from aacvp_cli.io.atomic import atomic_write_text
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.network.checkpoint import (
    DEFAULT_WEIGHTS,
    file_sha256,
    model_from_payload,
    read_checkpoint,
    save_checkpoint,
)
from aacvp_cli.network.fast_inference import resolve_precision
from aacvp_cli.scene.model import Scene
from aacvp_cli.training.config import GRAD_CLIP, AdaptConfig, resolve_layout
from aacvp_cli.training.photometric import self_supervised_loss
from aacvp_cli.training.train import TrainConfig, collate, run_batch

log = logging.getLogger(__name__)
#: Held-out points a project needs for the validation to mean something.
MIN_HELD_OUT = 100
#: References scored at each validation (evenly spread over the project).
VALIDATION_REFERENCES = 12
#: References per forward pass of the held-out check.
VALIDATION_BATCH = 4
#: Most pyramid levels of a training crop taken at the depth stage's resolution.
DEPTH_SCALE_LEVELS = 2


@dataclass
class AdaptResult:
    """What an adaptation did; ``kept`` says whether ``adapted.pt`` was written."""

    project: str
    weights: str
    weights_sha256: str
    before: float
    after: float
    kept: bool
    iterations: int
    minutes: float
    held_out_points: int
    validation_references: list[str]
    history: list[dict] = field(default_factory=list)
    config: dict = field(default_factory=dict)
    path: str | None = None
    depth_check: dict | None = None

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"


def held_out_score(model, arrays: dict, refs: list[int], views: int = 5,
                   batch_size: int = VALIDATION_BATCH) -> float:
    """Share of the held-out points of ``refs`` whose depth is within 1 % (eval mode).

    Each reference runs at the arrays' resolution with its best ``views - 1`` sources and the
    pyramid levels inference would use at that size, ``batch_size`` references at a time (the
    same depths as one at a time in eval mode; PyTorch's CPU heuristic sends small float32 3D
    convolutions of a batch of one to its slow native path instead of oneDNN's).
    """
    depth_cfg = SampleConfig(views, arrays["images"].shape[2:0:-1], 1.0, False, views - 1)
    height = arrays["images"].shape[1]
    was_training = model.training
    model.eval()
    hits = total = 0
    with torch.no_grad():
        for first in range(0, len(refs), batch_size):
            chunk = refs[first:first + batch_size]
            batch = collate([make_sample(arrays, depth_cfg, np.random.default_rng(0), ref=ref)
                             for ref in chunk], "cpu")
            out = model(batch["images"], batch["K"], batch["cam_from_world"],
                        batch["depth_min"], batch["depth_max"], levels=auto_levels(height),
                        depth_config=DepthConfig())
            for pred, ref in zip(out["depths"][0], chunk, strict=True):
                truth = torch.from_numpy(arrays["held_out_depths"][ref])
                ok = truth > 0
                rel = (pred[ok] - truth[ok]).abs() / truth[ok]
                hits += int((rel < 0.01).sum())
                total += int(ok.sum())
    model.train(was_training)
    return hits / total if total else float("nan")


def validation_points(scene, cfg: AdaptConfig) -> np.ndarray:
    """(N,) bool over ``scene.points``: the held-out points adapt validates on (its seeded
    split, reliable ones only: tracks of 3+ images, low reprojection error)."""
    from aacvp_cli.data.sparse_projects import reliable_points
    from aacvp_cli.scene.colmap import read_reconstruction

    held = held_out_split(len(scene.points), cfg.held_out, cfg.seed)
    return held & reliable_points(read_reconstruction(scene.model_dir), scene.point_ids)


def _validation_refs(arrays: dict) -> list[int]:
    counts = (arrays["held_out_depths"] > 0).reshape(len(arrays["images"]), -1).sum(1)
    usable = np.flatnonzero(counts >= 5)
    if len(usable) <= VALIDATION_REFERENCES:
        return [int(i) for i in usable]
    picks = np.linspace(0, len(usable) - 1, VALIDATION_REFERENCES).round().astype(int)
    return [int(usable[i]) for i in picks]


def _freeze_batchnorm(model) -> None:
    for module in model.modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.eval()


@dataclass
class PreparedProject:
    """What adapt trains and validates on: the project's arrays at the training resolution
    (short side twice the crop's) with the held-out split, the validation references (indices
    into the arrays' views), the number of held-out points, the loaded scene and, with
    ``depth_share`` > 0, the same arrays at the depth stage's own resolution (else None)."""

    arrays: dict
    refs: list[int]
    held_points: int
    scene: Scene | None = None
    depth_arrays: dict | None = None


def depth_stage_short_side(scene, max_size: int | None = None) -> int:
    """The short side of the scene's largest image in the depth stage's processed grid
    (``inference.images.processed_size`` at ``--max-size``, default ``InferenceConfig``'s)."""
    from aacvp_cli.config import InferenceConfig
    from aacvp_cli.inference.images import processed_size

    max_size = InferenceConfig().max_size if max_size is None else max_size
    grid = processed_size(max(scene.views, key=lambda v: v.width * v.height), max_size)
    return min(grid.width, grid.height)


def depth_levels(short_side: int) -> int:
    """Pyramid levels above the finest for training crops at the depth stage's resolution:
    the depth stage's own (``auto_levels``), at most 2 so that a crop's coarsest level keeps
    some context (its finest levels then see the pixel scales of the depth stage's)."""
    return min(DEPTH_SCALE_LEVELS, auto_levels(short_side))


def prepare_project(project: Path, work: Path, cfg: AdaptConfig,
                    images: Path | None = None) -> PreparedProject:
    """The project's arrays with the held-out split, the validation references and the number
    of held-out points (InputError when the project is too small to hold any out)."""
    from aacvp_cli.scene.colmap import load_scene

    scene = load_scene(project, images=images, out_dir=work)  # loaded once, for both steps
    held = held_out_split(len(scene.points), cfg.held_out, cfg.seed)
    if len(scene.views) < cfg.views:
        raise InputError(f"{project} has {len(scene.views)} registered images; adapt needs at "
                         f"least {cfg.views}.")
    if held.sum() < MIN_HELD_OUT:
        # the share that would hold out about 10 % more than the minimum, when one exists
        share = 1.1 * MIN_HELD_OUT / max(len(scene.points), 1)
        hint = (f"pass a larger --held-out (about {share:.2f}) or use a larger project"
                if share < 0.5 else "adapt needs a larger project")
        raise InputError(
            f"{project} has {len(scene.points)} sparse points in {len(scene.views)} images: "
            f"--held-out {cfg.held_out:g} sets aside {int(held.sum())}, too few to hold out "
            f"{MIN_HELD_OUT} points for validation; {hint}.")
    arrays = sparse_project_arrays(project, work, cfg.size, images=images, held_out=held,
                                   run_dir=work, scene=scene)
    depth_arrays = None
    if cfg.depth_share > 0:
        upscale = depth_stage_short_side(scene) / min(cfg.size)
        depth_arrays = sparse_project_arrays(project, work, cfg.size, upscale=upscale,
                                             images=images, held_out=held, run_dir=work,
                                             scene=scene)
    if cfg.pseudo_labels is not None:
        arrays = with_pseudo_labels(arrays, Path(cfg.pseudo_labels))
        if depth_arrays is not None:
            depth_arrays = with_pseudo_labels(depth_arrays, Path(cfg.pseudo_labels))
    refs = _validation_refs(arrays)
    if not refs:
        raise InputError(f"{project}: no image sees enough held-out points to validate.")
    return PreparedProject(arrays, refs, int(held.sum()), scene, depth_arrays)


def _save_state(path: Path, state: dict) -> None:
    from aacvp_cli.io.atomic import atomic_open

    with atomic_open(path, "wb") as handle:
        torch.save(state, handle)


def _settings(cfg: AdaptConfig) -> dict:
    """What must match for a saved adaptation to be continued (not the budget, the device,
    the memory layout or the check after training)."""
    return json.loads(json.dumps({k: v for k, v in asdict(cfg).items()
                                  if k not in ("minutes", "device", "depth_check", "layout")}))


def _set_aside_earlier_weights(out_dir: Path) -> None:
    """A new adaptation in ``out_dir`` renames an earlier one's ``adapted.pt`` to
    ``adapted_previous.pt``: the folder's ``adapted.pt`` is then always the one its
    ``adapt.json`` describes (absent when that run kept nothing), and nothing is lost."""
    layout = OutputLayout(out_dir)
    if layout.adapted_weights.is_file():
        layout.adapted_weights.replace(layout.previous_weights)
        log.warning("An earlier adaptation's weights in %s are now %s (a new one starts).",
                    out_dir, layout.previous_weights.name)


def _load_state(path: Path, weights_sha: str, cfg: AdaptConfig) -> dict | None:
    """The saved state of an earlier run in the same folder, or None when there is none;
    ``InputError`` when it was adapted from other weights or with other settings."""
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file means: start afresh
        raise InputError(f"The saved adaptation {path} cannot be read ({exc}); delete it or "
                         "run without --resume.") from None
    if state.get("weights_sha256") != weights_sha:
        raise InputError(f"The saved adaptation in {path.parent} started from other weights; "
                         "pass the same --weights or run without --resume.")
    if state.get("settings") != _settings(cfg):
        raise InputError(f"The saved adaptation in {path.parent} used other settings "
                         "(--held-out, --photometric, --seed, ...); run without --resume.")
    return state


def adapt(project: Path, out_dir: Path, cfg: AdaptConfig, weights: Path | None = None,
          images: Path | None = None, on_step: Callable[[dict], None] | None = None,
          prepared: PreparedProject | None = None,
          resume: bool = False) -> AdaptResult:
    """Fine-tune ``weights`` (default: the shipped file) on ``project``; see the module.

    ``prepared``: what :func:`prepare_project` returned, when already called (it raises the
    input errors, so a caller can run it before showing progress).
    Writes ``out_dir/adapted.pt`` (when the held-out score improved) and ``out_dir/adapt.json``.
    Ctrl-C stops the fine-tuning early and keeps the best state so far; ``resume`` continues
    the run saved in ``out_dir`` (``adapt_state.pt``) up to ``cfg.minutes`` in all.
    """
    weights = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prepared = prepared or prepare_project(project, out_dir, cfg, images)
    arrays, refs, held_points = prepared.arrays, prepared.refs, prepared.held_points
    payload = read_checkpoint(weights)
    model = model_from_payload(payload, weights).to(cfg.device)
    model.amp_dtype = resolve_precision(cfg.precision, cfg.device)
    model.set_layout(resolve_layout(cfg.layout, model.amp_dtype is None,
                                    torch.device(cfg.device).type))
    train_cfg = TrainConfig(out_dir=out_dir, cache_dir=out_dir, levels=1, num_views=cfg.views,
                            size=cfg.size, network=model.config)
    depth_cfg = None
    if prepared.depth_arrays is not None:
        depth_cfg = replace(
            train_cfg, levels=depth_levels(prepared.depth_arrays["images"].shape[1]))
    weights_sha = file_sha256(weights)
    state_path = OutputLayout(out_dir).adapt_state
    saved = _load_state(state_path, weights_sha, cfg) if resume else None
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    if saved is None:
        _set_aside_earlier_weights(out_dir)
        before = held_out_score(model, arrays, refs)
        best_score, best_state = before, copy.deepcopy(model.state_dict())
        history = [{"iteration": 0, "held_out_within_1pct": before}]
        iteration, spent = 0, 0.0
    else:
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        rng.bit_generator.state = saved["rng"]
        before, best_score, best_state = saved["before"], saved["best_score"], saved["best_state"]
        history, iteration, spent = saved["history"], saved["iteration"], saved["seconds"]
        log.info("resuming the adaptation in %s at iteration %d (%.1f of %.1f minutes spent)",
                 out_dir, iteration, spent / 60, cfg.minutes)
    sample_cfg = SampleConfig(cfg.views, cfg.size, scale_jitter=1.25, colour_jitter=False)
    model.train()
    _freeze_batchnorm(model)
    start = time.monotonic() - spent
    score = history[-1]["held_out_within_1pct"]
    settings = _settings(cfg)

    def save_state() -> None:
        _save_state(state_path, {
            "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "rng": rng.bit_generator.state, "before": before, "best_score": best_score,
            "best_state": best_state, "history": history, "iteration": iteration,
            "seconds": time.monotonic() - start, "weights_sha256": weights_sha,
            "settings": settings})

    def validate() -> float:
        """Score the held-out points now, record it, keep the state when it is the best."""
        nonlocal best_score, best_state
        value = held_out_score(model, arrays, refs)
        history.append({"iteration": iteration, "held_out_within_1pct": value})
        if value > best_score:
            best_score, best_state = value, copy.deepcopy(model.state_dict())
        return value

    try:
        while time.monotonic() - start < 60 * cfg.minutes:
            at_depth_scale = depth_cfg is not None and rng.random() < cfg.depth_share
            source = prepared.depth_arrays if at_depth_scale else arrays
            batch = collate([make_sample(source, sample_cfg, rng)
                             for _ in range(cfg.batch_size)], cfg.device)
            out, _, loss, _ = run_batch(model, batch, depth_cfg if at_depth_scale else train_cfg)
            loss = loss + self_supervised_loss(batch, out["depths"][0], cfg.photometric,
                                               cfg.smoothness)
            optimizer.zero_grad(set_to_none=True)
            if loss.requires_grad and torch.isfinite(loss):
                loss.backward()
                if torch.isfinite(torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP)):
                    optimizer.step()
            iteration += 1
            info = {"iteration": iteration, "loss": float(loss.detach()), "score": score,
                    "before": before, "elapsed": time.monotonic() - start}
            if iteration % cfg.val_every == 0:
                score = info["score"] = validate()
                save_state()
            if on_step is not None:
                on_step(info)
    except KeyboardInterrupt:
        log.warning("adapt interrupted at iteration %d: keeping the best state so far "
                    "(--resume continues it)", iteration)
        save_state()
    if iteration % cfg.val_every or history[-1]["iteration"] != iteration:
        validate()
        save_state()
    kept = best_score > before
    result = AdaptResult(
        project=str(Path(project).resolve()), weights=str(weights),
        weights_sha256=weights_sha, before=before, after=best_score, kept=kept,
        iterations=iteration, minutes=(time.monotonic() - start) / 60,
        held_out_points=held_points,
        validation_references=[str(arrays["names"][i]) for i in refs], history=history,
        config={**asdict(cfg), "size": list(cfg.size)})
    if kept:
        model.load_state_dict(best_state)
        path = OutputLayout(out_dir).adapted_weights
        save_checkpoint(path, model, {"adapt": json.loads(result.to_json()),
                                      "iteration": payload.get("iteration"),
                                      "init_iterations": payload.get("init_iterations")})
        result.path = str(path)
    atomic_write_text(OutputLayout(out_dir).adapt_record, result.to_json())
    return result
