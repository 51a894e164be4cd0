"""AACVP-MVSNet: pyramid features, coarse plane sweep, per-level depth residuals.

Shapes: ``B`` batch, ``V`` views (reference at index 0), ``S = V - 1`` sources, ``D`` hypotheses.
Convention: pixel-centre (COLMAP); intrinsics are those of the finest (input) image.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import torch
from torch import nn

from aacvp_cli.config import FEATURE_LAYOUTS, DepthConfig, NetworkConfig
from aacvp_cli.network.cost_volume import build_cost_volume
from aacvp_cli.network.features import FeatureExtractor, extract_features
from aacvp_cli.network.hypotheses import (
    epipolar_depth_step,
    residual_planes,
    sweep_planes,
    upsample_depth,
)
from aacvp_cli.network.pyramid import (
    image_pyramid,
    level_intrinsics,
    normalize_images,
    pad_to_multiple,
)
from aacvp_cli.network.regularization import CostRegularizer, tied_copy
from aacvp_cli.network.source_weights import SourceWeighting

# Without autograd, images larger than this many pixels are run through the feature extractor
# in overlapping row chunks (same result, bounded memory: about 270 MB of activations).
FEATURE_CHUNK_PIXELS = 1 << 19


@dataclass
class LevelInputs:
    """What one level needs besides the hypotheses (one reference tile and its sources).

    ref: (B, C, H, W) reference features (the tile); srcs: S x (B, C, Hs, Ws) full source
    features; K_ref: (B, 3, 3); K_srcs: S x (B, 3, 3); src_from_ref: S x (B, 4, 4);
    offset: the tile's top-left pixel in the reference level.
    """

    ref: torch.Tensor
    srcs: list[torch.Tensor]
    K_ref: torch.Tensor
    K_srcs: list[torch.Tensor]
    src_from_ref: list[torch.Tensor]
    offset: tuple[int, int] = (0, 0)


@dataclass
class LevelOutput:
    """depth (B, H, W), prob (B, D, H, W), hypotheses (B, D, H, W), confidence (B, H, W)."""

    depth: torch.Tensor
    prob: torch.Tensor
    hypotheses: torch.Tensor
    confidence: torch.Tensor = field(default=None)


def expectation_confidence(prob: torch.Tensor, window: int = 4) -> torch.Tensor:
    """Probability mass of the ``window`` hypotheses around the expected index: (B, H, W) in [0, 1].

    Shapes: prob (B, D, H, W).
    """
    d = prob.shape[1]
    index = torch.arange(d, device=prob.device, dtype=prob.dtype)
    expected = torch.nan_to_num((prob * index[None, :, None, None]).sum(1), nan=0.0)
    start = (expected - (window - 1) / 2).round().clamp(0, max(d - window, 0)).long()
    cumulative = torch.cat([torch.zeros_like(prob[:, :1]), prob.cumsum(1)], dim=1)
    end = (start + window).clamp(max=d)
    mass = cumulative.gather(1, end[:, None]) - cumulative.gather(1, start[:, None])
    return mass[:, 0].clamp(0.0, 1.0)


def mode_expectation(prob: torch.Tensor, hypotheses: torch.Tensor, radius: int) -> torch.Tensor:
    """Expected hypothesis over the planes within ``radius`` of the most probable one: (B, H, W).

    The probabilities of those ``2 * radius + 1`` planes are renormalised. Where the softmax
    is split between two surfaces (a foreground edge over its background), the plain
    expectation lands between them, on neither; this one stays on the more probable surface.
    ``radius >= D - 1`` is the plain expectation. Shapes: prob, hypotheses (B, D, H, W).
    """
    index = torch.arange(prob.shape[1], device=prob.device)[None, :, None, None]
    near = (index - prob.argmax(1, keepdim=True)).abs() <= radius
    kept = prob * near
    return (kept * hypotheses).sum(1) / kept.sum(1).clamp_min(1e-12)


class AACVPMVSNet(nn.Module):
    """The network. ``forward`` runs the whole pyramid; the pipeline may instead call
    ``pyramid_features`` once per image and ``estimate_level`` per level and tile.
    """

    def __init__(self, config: NetworkConfig | None = None):
        super().__init__()
        self.config = config or NetworkConfig()
        channels = self.config.groups if self.config.cost_mode == "gwc" else 16
        self.features = FeatureExtractor(self.config.heads, self.config.attention_kernel,
                                         FEATURE_LAYOUTS[self.config.feature_layout])
        self.regularizer = CostRegularizer(channels)
        if self.config.level_norms:  # the same convolutions, BatchNorm of its own
            self.residual_regularizer = tied_copy(self.regularizer)
        self.source_weighting = (SourceWeighting(self.config.groups)
                                 if self.config.source_weights else None)
        self.amp_dtype: torch.dtype | None = None  # e.g. torch.bfloat16 for fast CPU inference
        # Inference-only knobs (see network/fast_inference.py); not weights, not in the state dict.
        self.channels_last = False  # NHWC features (the 2D convolutions)
        self.volumes_channels_last = False  # NDHWC cost volumes (the 3D U-Net)
        self.feature_chunk_pixels: int | None = FEATURE_CHUNK_PIXELS  # without autograd only

    def set_layout(self, layout: str) -> None:
        """Memory layout (the same results): ``ncdhw`` PyTorch's default, ``volumes`` NDHWC
        cost volumes, ``all`` NHWC features as well (``training.config.LAYOUTS``)."""
        if layout not in ("ncdhw", "volumes", "all"):
            raise ValueError(f"unknown layout {layout!r}")
        self.channels_last = layout == "all"
        self.volumes_channels_last = layout in ("volumes", "all")

    def _autocast(self, device: torch.device):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=self.amp_dtype)

    def pyramid_features(self, images: torch.Tensor, levels: int) -> list[torch.Tensor]:
        """Features of every pyramid level, finest first.

        Shapes: images (N, 3, H, W) float in [0, 1] with H, W multiples of ``2**levels`` ->
        ``levels + 1`` tensors (N, 16, H / 2**l, W / 2**l), float32,
        NCHW shape (NHWC memory layout with ``channels_last``).
        Without autograd, levels over ``feature_chunk_pixels`` go through the extractor a few
        images or overlapping rows at a time (same result, bounded memory).
        """
        out = []
        chunk = None if torch.is_grad_enabled() else getattr(self, "feature_chunk_pixels", None)
        channels_last = getattr(self, "channels_last", False)
        for image in image_pyramid(images, levels):
            with self._autocast(image.device):
                feats = extract_features(self.features, normalize_images(image), chunk,
                                         channels_last)
            feats = feats.float()
            # NHWC once here rather than in every warp (grid_sample reads NHWC 3-5x faster).
            out.append(feats.contiguous(memory_format=torch.channels_last) if channels_last
                       else feats)
        return out

    def estimate_level(self, inputs: LevelInputs, hypotheses: torch.Tensor,
                       residual: bool = False) -> LevelOutput:
        """Cost volume -> 3D U-Net -> softmax -> expected depth, for one level (or tile).

        Shapes: hypotheses (B, D, H, W) matching ``inputs.ref``'s H, W. ``residual``: the
        hypotheses are residual planes (a finer level), not the coarse plane sweep.
        """
        volume = build_cost_volume(
            inputs.ref, inputs.srcs, inputs.K_ref, inputs.K_srcs, inputs.src_from_ref,
            hypotheses, self.config.groups, self.config.cost_mode, inputs.offset,
            self.source_weighting,
        )
        if getattr(self, "volumes_channels_last", False):
            volume = volume.contiguous(memory_format=torch.channels_last_3d)
        regularizer = self.regularizer
        if residual and self.config.level_norms:
            regularizer = self.residual_regularizer
        with self._autocast(volume.device):
            logits = regularizer(volume)
        prob = torch.softmax(logits.float(), dim=1)
        depth = (prob * hypotheses).sum(1)
        return LevelOutput(depth, prob, hypotheses, expectation_confidence(prob))

    def forward(
        self,
        images: torch.Tensor,
        K: torch.Tensor,
        cam_from_world: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        levels: int = 2,
        depth_config: DepthConfig | None = None,
    ) -> dict[str, list[torch.Tensor] | torch.Tensor]:
        """Depth of the reference (view 0) at every level.

        Shapes: images (B, V, 3, H, W) float in [0, 1] (any H, W); K (B, V, 3, 3) of the input
        images; cam_from_world (B, V, 4, 4); depth_min, depth_max (B,) ->
        ``depths``: levels + 1 tensors (B, H_l, W_l), finest first, H_l = ceil(H / 2**l);
        ``confidence`` (B, H, W) in [0, 1]; ``probs`` / ``hypotheses``: per level, finest first.
        """
        cfg = (depth_config or DepthConfig()).for_network(self.config)
        b, v, _, h, w = images.shape
        padded, _ = pad_to_multiple(images.flatten(0, 1), 2**levels)
        feats = [f.unflatten(0, (b, v)) for f in self.pyramid_features(padded, levels)]
        ref_from_world = cam_from_world[:, 0]
        poses = [cam_from_world[:, s] @ torch.linalg.inv(ref_from_world) for s in range(1, v)]
        outputs: list[LevelOutput] = []
        for level in range(levels, -1, -1):
            k_level = level_intrinsics(K, level)
            inputs = LevelInputs(
                feats[level][:, 0], [feats[level][:, s] for s in range(1, v)],
                k_level[:, 0], [k_level[:, s] for s in range(1, v)], poses,
            )
            hh, ww = inputs.ref.shape[-2:]
            if not outputs:
                hyp = sweep_planes(depth_min, depth_max, cfg.coarse_planes, hh, ww,
                                   bool(cfg.inverse_depth), cfg.plane_motion,
                                   cfg.max_coarse_planes, **coarse_cameras(inputs))
            else:
                up = upsample_depth(outputs[-1].depth.detach(), hh, ww)
                step = epipolar_depth_step(up, inputs.K_ref, inputs.K_srcs, poses,
                                           cfg.pixel_interval)
                hyp = residual_planes(up, step, cfg.residual_planes, 1e-3 * depth_min)
            outputs.append(self.estimate_level(inputs, hyp, residual=bool(outputs)))
        outputs.reverse()  # finest first
        crop = [(-(-h // 2**lvl), -(-w // 2**lvl)) for lvl in range(levels + 1)]  # ceil
        confidence = combine_confidence(outputs, cfg.confidence_mode)
        return {
            "depths": [o.depth[:, : c[0], : c[1]] for o, c in zip(outputs, crop, strict=True)],
            "confidence": confidence[:, :h, :w],
            "probs": [o.prob for o in outputs],
            "hypotheses": [o.hypotheses for o in outputs],
        }


def coarse_cameras(inputs: LevelInputs) -> dict:
    """The cameras ``network.hypotheses.sweep_planes`` measures the sweep's motion with."""
    return {"K_ref": inputs.K_ref, "K_src": inputs.K_srcs, "src_from_ref": inputs.src_from_ref,
            "src_sizes": [tuple(src.shape[-2:]) for src in inputs.srcs]}


def combine_confidence(outputs: list[LevelOutput], mode: str = "finest") -> torch.Tensor:
    """Confidence of the finest level, or (``product``) times every coarser level's upsampled.

    ``photometric`` is the finest level's here: the depth stage multiplies in the match score
    afterwards (``inference.predict``). Shapes: outputs finest first -> (B, H, W) in [0, 1].
    """
    conf = outputs[0].confidence
    if mode == "product":
        h, w = conf.shape[-2:]
        for coarser in outputs[1:]:
            conf = conf * upsample_depth(coarser.confidence, h, w)
    elif mode not in ("finest", "photometric"):
        raise ValueError(f"unknown confidence mode {mode!r}")
    return conf
