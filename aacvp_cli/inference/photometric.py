"""Photometric refinement of a depth map: a short search around it for the best-matching depth.

The network's depth is a few pixels of epipolar motion from right on most of an image but
rarely within a fraction of a pixel. Around it, ``2 * half + 1`` depths per pixel, ``step_px``
pixels of epipolar motion apart, are scored by the normalized cross-correlation (NCC) of the
reference's grey window with each source's window warped at that depth (every pixel of the
window at its own depth: the window follows the network's surface, shifted). The score of a
depth is the mean of its best ``top_k`` sources (occluding sources do not vote). A pixel takes
the best depth, refined between planes by a parabola, only where the match is clear: its score
at least ``min_score``, the reference window textured, and the best depth not at the end of the
search (the network was further off than the search reaches). Elsewhere the network's depth
stays. The score of the depth each pixel ends with is returned as well: the depth stage
makes its confidence from it (``DepthConfig.confidence_mode`` ``photometric``), and with
``half = 0`` (:func:`match_score`) it is all that is computed.

Shapes: depth, reference grey (H, W); source grey S x (Hs, Ws); K (3, 3); src_from_ref S x
(4, 4). Convention: COLMAP pixels, pixel centres at ``x + 0.5``; ``grid_sample`` with
``align_corners=False`` (``geometry.warping``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from aacvp_cli.geometry.warping import warp_features
from aacvp_cli.network.hypotheses import epipolar_depth_step


@dataclass(frozen=True)
class PhotometricConfig:
    """The search: ``half`` depths either side, ``step_px`` pixels apart; NCC over
    ``window`` x ``window`` pixels; the best ``top_k`` sources vote; a refined depth needs a
    score of ``min_score`` and a reference window whose grey level varies by ``min_std``
    (0-1 grey) or more."""

    half: int = 6
    step_px: float = 0.5
    window: int = 11
    top_k: int = 2
    min_score: float = 0.5
    min_std: float = 0.03


def _box(values: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over ``window`` x ``window`` of (N, H, W), the image border excluded from it.

    On the CPU through OpenCV's running sums (a few ms per 640 x 480 map, whatever the
    window); elsewhere ``avg_pool2d``.
    """
    if values.device.type != "cpu":
        return F.avg_pool2d(values[:, None], window, stride=1, padding=window // 2,
                            count_include_pad=False)[:, 0]
    maps = values.detach().float().contiguous().numpy()
    size, border = (window, window), cv2.BORDER_CONSTANT
    count = cv2.boxFilter(np.ones(maps.shape[1:], np.float32), -1, size, normalize=False,
                          borderType=border)
    out = np.stack([cv2.boxFilter(m, -1, size, normalize=False, borderType=border) / count
                    for m in maps])
    return torch.from_numpy(out).to(values.dtype)


def ncc(ref: torch.Tensor, ref_mean: torch.Tensor, ref_var: torch.Tensor,
        warped: torch.Tensor, valid: torch.Tensor, window: int) -> torch.Tensor:
    """NCC of the reference windows with the warped source windows: (S, H, W) in [-1, 1].

    ``ref``, ``ref_mean``, ``ref_var``: (H, W); ``warped``, ``valid``: (S, H, W). A window with
    any sample outside its source (``valid`` False) scores -1.
    """
    mean = _box(warped, window)
    cov = _box(warped * ref[None], window) - mean * ref_mean[None]
    var = (_box(warped * warped, window) - mean * mean).clamp(min=0)
    score = cov / torch.sqrt(var * ref_var[None] + 1e-12)
    inside = _box(valid.float(), window) > 0.999
    return torch.where(inside, score.clamp(-1, 1), torch.full_like(score, -1.0))


#: The photometric confidence (:func:`photometric_confidence`): ``sigmoid(CONF_SCALE * (n +
#: SCORE_WEIGHT * (1 + s) / 2) + CONF_OFFSET)``, ``n = -log(1 - c)`` of the network's
#: confidence ``c``, ``s`` the score. ``SCORE_WEIGHT`` chosen on the sparse points of the three
#: training projects and two held-out synthetic scenes (the ranking improves on all five);
#: scale and offset fitted as a logistic regression of "within 1 %" on four synthetic
#: tuning scenes (``python benchmarks/fit_confidence.py``), so the confidence is about the
#: probability that the depth is within 1 % of the truth there.
SCORE_WEIGHT = 32.0
CONF_SCALE = 0.1742
CONF_OFFSET = -5.0964


def photometric_confidence(network: torch.Tensor, score: torch.Tensor) -> torch.Tensor:
    """Confidence (H, W) in (0, 1) from the network's (H, W, in [0, 1]) and the score of the
    final depth (H, W, in [-1, 1]); see ``SCORE_WEIGHT``. Monotone in both."""
    nines = -torch.log1p(-network.float().clamp(0.0, 1.0 - 1e-7))
    logit = CONF_SCALE * (nines + SCORE_WEIGHT * (1.0 + score.float()) / 2.0) + CONF_OFFSET
    return torch.sigmoid(logit).to(network.dtype)


#: Reference pixels refined at once; larger images go in bands of rows (bounded memory:
#: about 60 bytes per pixel and source for one depth, plus 4 bytes per pixel and depth).
BAND_PIXELS = 1 << 20


class PhotometricResult(NamedTuple):
    """depth: (H, W) the refined depth; refined: (H, W) bool, where it replaced the input;
    score: (H, W) in [-1, 1], the score of ``depth`` there (the best of the search where
    refined, else the input depth's; -1 where there is no depth)."""

    depth: torch.Tensor
    refined: torch.Tensor
    score: torch.Tensor


def photometric_refine(depth: torch.Tensor, ref_grey: torch.Tensor, src_greys: list[torch.Tensor],
                       K_ref: torch.Tensor, K_srcs: list[torch.Tensor],
                       src_from_ref: list[torch.Tensor],
                       cfg: PhotometricConfig | None = None,
                       band_pixels: int = BAND_PIXELS) -> PhotometricResult:
    """The refined depth, where it was refined and its score; see the module docstring.

    Pixels without depth (0) stay 0 and are never refined. Images above ``band_pixels`` are
    refined in bands of rows, each with the rows its windows need: the result is the same.
    """
    cfg = cfg or PhotometricConfig()
    depth = depth.float()
    height, width = depth.shape
    halo = cfg.window // 2
    rows = max(1, band_pixels // max(width, 1))
    out = PhotometricResult(torch.empty_like(depth), torch.zeros_like(depth, dtype=torch.bool),
                            torch.empty_like(depth))
    for top in range(0, height, rows):
        bottom = min(height, top + rows)
        lo, hi = max(0, top - halo), min(height, bottom + halo)
        band = _refine_band(depth[lo:hi], ref_grey[lo:hi].float(), src_greys, K_ref, K_srcs,
                            src_from_ref, cfg, lo)
        for whole, part in zip(out, band, strict=True):
            whole[top:bottom] = part[top - lo: bottom - lo]
    return out


def match_score(depth: torch.Tensor, ref_grey: torch.Tensor, src_greys: list[torch.Tensor],
                K_ref: torch.Tensor, K_srcs: list[torch.Tensor], src_from_ref: list[torch.Tensor],
                cfg: PhotometricConfig | None = None) -> torch.Tensor:
    """(H, W) the score of ``depth`` itself (:func:`photometric_refine`'s, no search)."""
    cfg = replace(cfg or PhotometricConfig(), half=0)
    return photometric_refine(depth, ref_grey, src_greys, K_ref, K_srcs, src_from_ref,
                              cfg).score


def _refine_band(depth: torch.Tensor, ref: torch.Tensor, src_greys: list[torch.Tensor],
                 K_ref: torch.Tensor, K_srcs: list[torch.Tensor],
                 src_from_ref: list[torch.Tensor], cfg: PhotometricConfig,
                 top: int) -> PhotometricResult:
    """:func:`photometric_refine` of the rows from ``top`` on (``depth``, ``ref``: (h, W))."""
    height, width = depth.shape
    k_ref = K_ref.float()[None]
    k_srcs = [k.float()[None] for k in K_srcs]
    poses = [p.float()[None] for p in src_from_ref]
    offset = (0, top)
    step = epipolar_depth_step(depth[None].clamp(min=1e-6), k_ref, k_srcs, poses, cfg.step_px,
                               offset)[0]
    ref_mean = _box(ref[None], cfg.window)[0]
    ref_var = (_box((ref * ref)[None], cfg.window)[0] - ref_mean * ref_mean).clamp(min=0)
    top_k = min(cfg.top_k, len(src_greys))

    def score(hypothesis: torch.Tensor) -> torch.Tensor:
        warped, valid = [], []
        for grey, k_src, pose in zip(src_greys, k_srcs, poses, strict=True):
            sample, mask = warp_features(grey.float()[None, None], k_ref, k_src, pose,
                                         hypothesis.clamp(min=1e-6)[None, None], offset)
            warped.append(sample[0, 0, 0])
            valid.append(mask[0, 0])
        per_source = ncc(ref, ref_mean, ref_var, torch.stack(warped), torch.stack(valid),
                         cfg.window)
        return per_source.topk(top_k, dim=0).values.mean(0)

    offsets = range(-cfg.half, cfg.half + 1)
    scores = depth.new_empty(len(offsets), height, width)
    for row, planes in enumerate(offsets):
        scores[row] = score(depth + planes * step)
    best_score, best = scores.max(0)
    inner = (best > 0) & (best < len(offsets) - 1)
    below = scores.gather(0, (best - 1).clamp(min=0)[None])[0]
    above = scores.gather(0, (best + 1).clamp(max=len(offsets) - 1)[None])[0]
    curvature = below - 2 * best_score + above
    shift = torch.where(inner & (curvature < -1e-6), 0.5 * (below - above) / curvature,
                        torch.zeros_like(curvature)).clamp(-0.5, 0.5)
    refined_depth = depth + ((best - cfg.half).float() + shift) * step
    keep = (inner & (best_score >= cfg.min_score) & (ref_var.sqrt() >= cfg.min_std)
            & (depth > 0) & (refined_depth > 0))
    final_score = torch.where(keep, best_score, scores[cfg.half])
    final_score = torch.where(depth > 0, final_score, torch.full_like(final_score, -1.0))
    return PhotometricResult(torch.where(keep, refined_depth, depth), keep, final_score)

