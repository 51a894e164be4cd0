"""Depth of one reference from cached feature pyramids, coarse to fine, tile by tile.

Follows ``AACVPMVSNet.forward``: uniform planes between the ends of the depth range at the
coarsest level, then at every finer level the upsampled depth, the per-pixel epipolar step and
``residual_planes`` symmetric around it (clamped at ``1e-3 * depth_min``). Each level's
hypotheses are built for the whole level; levels too large for the memory budget are run in
tiles (``tiling.py``) and stitched from the tile cores, which gives the untiled result.

Shapes: features ``(1, C, H_l, W_l)`` per level, finest first, on the grid padded to a multiple
of ``2**levels``. Convention: COLMAP pixels; ``K`` is that of the processed finest image.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from aacvp_cli.config import DepthConfig
from aacvp_cli.inference.photometric import (
    PhotometricConfig,
    PhotometricResult,
    match_score,
    photometric_confidence,
    photometric_refine,
)
from aacvp_cli.inference.tiling import Tile, choose_tile, plan_tiles
from aacvp_cli.network.hypotheses import (
    epipolar_depth_step,
    far_end_beyond,
    residual_planes,
    sweep_planes,
    upsample_depth,
)
from aacvp_cli.network.model import (
    LevelInputs,
    LevelOutput,
    coarse_cameras,
    combine_confidence,
    mode_expectation,
)
from aacvp_cli.network.pyramid import level_intrinsics

log = logging.getLogger(__name__)

#: Depths further than this fraction outside the depth range are dropped (set to 0).
RANGE_SLACK = 0.25


@dataclass
class ViewInput:
    """One image as the predictor needs it.

    features: pyramid features, finest first (see the module docstring); K: (3, 3) of the
    processed image; cam_from_world: (4, 4) float64 numpy; height, width: processed size
    (unpadded); grey: (height, width) float32 grey levels in [0, 1] of the processed image,
    which the photometric refinement needs (``DepthConfig.photometric``).
    """

    features: list[torch.Tensor]
    K: np.ndarray
    cam_from_world: np.ndarray
    height: int
    width: int
    grey: torch.Tensor | None = None


@dataclass
class LevelTiming:
    """What one level cost: its size, hypotheses, tiles and seconds."""

    level: int
    height: int
    width: int
    planes: int
    tiles: int
    seconds: float

    def to_dict(self) -> dict:
        return {"level": self.level, "size": [self.width, self.height], "planes": self.planes,
                "tiles": self.tiles, "seconds": round(self.seconds, 4)}


@dataclass
class DepthPrediction:
    """Finest depth and confidence, float32 ``(h, w)`` in the processed grid (0 = no depth)."""

    depth: np.ndarray
    confidence: np.ndarray
    levels: list[LevelTiming] = field(default_factory=list)
    photometric_seconds: float | None = None  # the photometric refinement's, when it ran


def _tensor(array: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(array, dtype=np.float32), device=device)[None]


def level_inputs(ref: ViewInput, sources: list[ViewInput], level: int) -> LevelInputs:
    """The whole-level ``LevelInputs`` of ``level`` (batch of one).

    Convention: pixel-centre; ``K`` of level ``l`` is the processed ``K`` with rows 0 and 1
    times ``2**-l``; ``src_from_ref = src.cam_from_world @ inv(ref.cam_from_world)``.
    """
    device = ref.features[level].device
    inverse = np.linalg.inv(ref.cam_from_world)
    k_ref = level_intrinsics(_tensor(ref.K, device), level)
    return LevelInputs(
        ref=ref.features[level],
        srcs=[s.features[level] for s in sources],
        K_ref=k_ref,
        K_srcs=[level_intrinsics(_tensor(s.K, device), level) for s in sources],
        src_from_ref=[_tensor(s.cam_from_world @ inverse, device) for s in sources],
    )


def run_level(model, inputs: LevelInputs, hypotheses: torch.Tensor, tiles: list[Tile],
              residual: bool = False, coarse_window: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(depth, confidence)`` (1, H, W) of a level, from ``tiles`` stitched by their cores.

    ``residual``: a finer level (residual planes), not the coarse plane sweep;
    ``coarse_window`` above 0: the coarse level's depth is read over that many planes either
    side of its most probable one (``mode_expectation``), not over all of them.
    Convention: every tile passes its top-left pixel as ``offset``, so its pixel centres are
    those of the whole level.
    """
    window = 0 if residual else coarse_window
    if len(tiles) == 1:
        out = model.estimate_level(inputs, hypotheses, residual)
        return _readout(out, window), out.confidence
    depth = hypotheses.new_zeros(hypotheses.shape[0], *hypotheses.shape[2:])
    confidence = torch.zeros_like(depth)
    for tile in tiles:
        sub = LevelInputs(
            ref=inputs.ref[..., tile.y0 : tile.y1, tile.x0 : tile.x1].contiguous(),
            srcs=inputs.srcs, K_ref=inputs.K_ref, K_srcs=inputs.K_srcs,
            src_from_ref=inputs.src_from_ref, offset=tile.offset,
        )
        hyp = hypotheses[..., tile.y0 : tile.y1, tile.x0 : tile.x1].contiguous()
        out = model.estimate_level(sub, hyp, residual)
        rows, cols = tile.core_in_tile
        depth[:, tile.cy0 : tile.cy1, tile.cx0 : tile.cx1] = _readout(out, window)[:, rows, cols]
        confidence[:, tile.cy0 : tile.cy1, tile.cx0 : tile.cx1] = out.confidence[:, rows, cols]
        del out, sub, hyp
    return depth, confidence


def _readout(out: LevelOutput, window: int) -> torch.Tensor:
    """The level's depth (B, H, W): its expectation, or over ``window`` planes of its mode."""
    if window <= 0:
        return out.depth
    return mode_expectation(out.prob, out.hypotheses, window).to(out.depth.dtype)


def level_hypotheses(inputs: LevelInputs, previous: torch.Tensor | None, cfg: DepthConfig,
                     depth_min: torch.Tensor, depth_max: torch.Tensor) -> torch.Tensor:
    """(1, D, H, W): coarse planes (``previous`` None) or residual planes around ``previous``.

    The coarse planes are ``cfg.coarse_planes`` of them, or more with ``cfg.plane_motion``
    where those would move the projections in the sources by more than that per plane.
    """
    hh, ww = inputs.ref.shape[-2:]
    if previous is None:
        return sweep_planes(depth_min, depth_max, cfg.coarse_planes, hh, ww,
                            bool(cfg.inverse_depth), cfg.plane_motion, cfg.max_coarse_planes,
                            **coarse_cameras(inputs))
    up = upsample_depth(previous, hh, ww)
    step = epipolar_depth_step(up, inputs.K_ref, inputs.K_srcs, inputs.src_from_ref,
                               cfg.pixel_interval)
    return residual_planes(up, step, cfg.residual_planes, 1e-3 * depth_min)


def predict_depth(
    model,
    ref: ViewInput,
    sources: list[ViewInput],
    depth_range: tuple[float, float],
    levels: int,
    cfg: DepthConfig | None = None,
    budget_bytes: int = 1 << 30,
    tile: int | None = None,
    refine: bool = True,
) -> DepthPrediction:
    """Depth and confidence of ``ref`` from ``sources`` (run under ``torch.inference_mode``).

    ``budget_bytes`` bounds every level's cost volume (levels above it are tiled); an explicit
    ``tile`` tiles every level larger than it. Depths outside the range (its far end moved
    by ``cfg.far_planes``) by more than ``RANGE_SLACK`` and non-finite ones become 0, with
    confidence 0. With ``cfg.photometric`` and a grey image in every view (the runner gives
    them), the finest depth is refined photometrically (``inference.photometric``; with
    ``refine`` False it is only scored, for a reference whose pose the refinement should not
    trust) and, with ``cfg.confidence_mode`` ``photometric``, the confidence is made from the
    finest level's and that score (``inference.photometric.photometric_confidence``).
    """
    cfg = (cfg or DepthConfig()).for_network(model.config)
    device = ref.features[0].device
    depth_range = (float(depth_range[0]),
                   far_end_beyond(float(depth_range[0]), float(depth_range[1]),
                                  cfg.coarse_planes, cfg.far_planes, bool(cfg.inverse_depth)))
    dmin = torch.tensor([float(depth_range[0])], device=device)
    dmax = torch.tensor([float(depth_range[1])], device=device)
    previous, outputs, timings = None, [], []
    for level in [*range(levels, -1, -1), *[0] * cfg.refine_passes]:
        start = time.perf_counter()
        inputs = level_inputs(ref, sources, level)
        hyp = level_hypotheses(inputs, previous, cfg, dmin, dmax)
        hh, ww = hyp.shape[-2:]
        core = choose_tile(hh, ww, hyp.shape[1], budget_bytes, tile)
        tiles = plan_tiles(hh, ww, core)
        depth, confidence = run_level(model, inputs, hyp, tiles, residual=previous is not None,
                                      coarse_window=cfg.coarse_window)
        outputs.append(LevelOutput(depth, None, None, confidence))
        previous = depth
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        timings.append(LevelTiming(level, hh, ww, hyp.shape[1], len(tiles),
                                   time.perf_counter() - start))
        del hyp, inputs
    outputs.reverse()
    confidence = combine_confidence(outputs, cfg.confidence_mode)
    depth = outputs[0].depth[0, : ref.height, : ref.width]
    confidence = confidence[0, : ref.height, : ref.width]
    photometric_seconds = None
    if cfg.photometric and ref.grey is not None and all(s.grey is not None for s in sources):
        start = time.perf_counter()
        depth, _, score = refine_photometrically(depth, ref, sources, refine)
        if cfg.confidence_mode == "photometric":
            confidence = photometric_confidence(confidence, score)
        photometric_seconds = time.perf_counter() - start
    depth_np, conf_np = clean_depth(depth.float().cpu().numpy(),
                                    confidence.float().cpu().numpy(), depth_range)
    return DepthPrediction(depth_np, conf_np, timings, photometric_seconds)


def refine_photometrically(depth: torch.Tensor, ref: ViewInput, sources: list[ViewInput],
                           refine: bool = True,
                           cfg: PhotometricConfig | None = None) -> PhotometricResult:
    """``inference.photometric.photometric_refine`` of the finest depth (H, W) with the grey
    images of ``ref`` and ``sources`` (every view must have one), or with ``refine`` False
    the depth as it is (nothing refined) and its ``match_score``; ``cfg``: the search
    (default ``PhotometricConfig()``)."""
    device = depth.device
    inverse = np.linalg.inv(ref.cam_from_world)
    args = (depth, ref.grey.to(device), [s.grey.to(device) for s in sources],
            torch.as_tensor(ref.K, device=device),
            [torch.as_tensor(s.K, device=device) for s in sources],
            [torch.as_tensor(s.cam_from_world @ inverse, device=device) for s in sources], cfg)
    if not refine:
        return PhotometricResult(depth, torch.zeros_like(depth, dtype=torch.bool),
                                 match_score(*args))
    return photometric_refine(*args)


def clean_depth(depth: np.ndarray, confidence: np.ndarray, depth_range: tuple[float, float],
                slack: float = RANGE_SLACK) -> tuple[np.ndarray, np.ndarray]:
    """Depth 0 (and confidence 0) where it is not finite or outside the range by ``slack``."""
    lo, hi = depth_range[0] * (1.0 - slack), depth_range[1] * (1.0 + slack)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & np.isfinite(confidence) & (depth >= lo) & (depth <= hi)
    depth = np.where(valid, depth, 0.0).astype(np.float32)
    confidence = np.where(valid, np.clip(confidence, 0.0, 1.0), 0.0).astype(np.float32)
    return depth, confidence
