"""Typed, frozen configuration of each stage. Library code never reads CLI arguments."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, replace

from aacvp_cli.errors import InputError

#: The feature extractor's channels, input to output, of its 8 conv 3x3 layers (the attention
#: layer keeps the last): the paper's, and a light one with the same depth and receptive field
#: and 33 instead of 119 thousand multiply-adds per pixel in its convolutions, its weights
#: distilled from a paper-layout file (``training/distill.py``).
FEATURE_LAYOUTS = {
    "paper": (3, 64, 64, 64, 32, 32, 32, 16, 16),
    "light": (3, 32, 32, 32, 16, 16, 16, 16, 16),
}

#: How the coarse planes are placed: uniform in inverse depth, or in depth.
COARSE_SPACINGS = ("inverse", "depth")


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of AACVP-MVSNet (what a checkpoint must match).

    groups: G of the group-wise correlation; heads: attention heads H; cost_mode: ``gwc`` or
    ``variance`` (the CVP-MVSNet baseline); attention_kernel: k of the k x k neighbourhood.
    coarse_spacing: how the coarse planes were placed in training (``inverse``: uniform in
    1/depth, ``depth``: uniform in depth), used again at inference; level_norms: the 3D U-Net
    keeps one set of BatchNorm statistics for the coarse plane sweep and one for the residual
    levels (their volumes differ: 48 planes over the range against 8 planes of one pixel);
    source_weights: the cost volume weights each source per pixel by a small learned network
    (``network/source_weights.py``) instead of the paper's plain mean. feature_layout: the
    feature extractor's channels, a key of :data:`FEATURE_LAYOUTS` (``paper``, or ``light``
    with 3.6 times fewer multiply-adds per pixel); files without the field are ``paper``.
    Checkpoints written before coarse_spacing and level_norms existed read as
    :data:`LEGACY_NETWORK`.
    """

    groups: int = 4
    heads: int = 1
    attention_kernel: int = 3
    cost_mode: str = "gwc"
    coarse_spacing: str = "inverse"
    level_norms: bool = True
    source_weights: bool = False
    feature_layout: str = "paper"

    def __post_init__(self):
        if self.feature_layout not in FEATURE_LAYOUTS:
            raise ValueError(f"feature_layout must be one of {', '.join(FEATURE_LAYOUTS)}, "
                             f"not {self.feature_layout!r}")
        if self.coarse_spacing not in COARSE_SPACINGS:
            raise ValueError(f"coarse_spacing must be one of {', '.join(COARSE_SPACINGS)}, "
                             f"not {self.coarse_spacing!r}")
        if self.source_weights and self.cost_mode != "gwc":
            raise ValueError("source weights need the gwc cost volume")

    def to_dict(self) -> dict:
        return asdict(self)


#: What a checkpoint's missing fields mean: the paper's single set of BatchNorm statistics and
#: coarse planes uniform in depth (every checkpoint written before session 6).
LEGACY_NETWORK = {"coarse_spacing": "depth", "level_norms": False}


#: The most coarse plane spacings ``far_planes`` may add beyond a depth range.
MAX_FAR_PLANES = 48.0


def check_far_planes(value: float) -> float:
    """``value`` as a float if it is a valid ``far_planes`` (0 to ``MAX_FAR_PLANES``), else an
    ``InputError`` naming ``--far-planes``."""
    if not 0.0 <= value <= MAX_FAR_PLANES:
        raise InputError(f"--far-planes takes plane spacings between 0 and {MAX_FAR_PLANES:g}, "
                         f"not {value}.")
    return float(value)


MAX_PLANE_MOTION = 64.0  # coarse-level pixels, the most --plane-motion takes


def check_plane_motion(value: float) -> float:
    """``value`` as a float if it is a valid ``plane_motion`` (0 to ``MAX_PLANE_MOTION``
    coarse-level pixels), else an ``InputError`` naming ``--plane-motion``."""
    if not 0.0 <= value <= MAX_PLANE_MOTION:
        raise InputError(f"--plane-motion takes coarse-level pixels between 0 and "
                         f"{MAX_PLANE_MOTION:g}, not {value}.")
    return float(value)


#: The sides a WIDTHxHEIGHT option takes, in pixels.
MIN_SIDE, MAX_SIDE = 16, 8192


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``; anything else (or a side outside ``MIN_SIDE`` to
    ``MAX_SIDE``) an ``InputError`` naming ``option``."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if match is None or not all(MIN_SIDE <= int(v) <= MAX_SIDE for v in match.groups()):
        raise InputError(
            f"{option} must be WIDTHxHEIGHT with sides from {MIN_SIDE} to {MAX_SIDE} pixels, "
            f"e.g. 640x480 (got '{text}')."
        )
    return int(match.group(1)), int(match.group(2))


@dataclass(frozen=True)
class DepthConfig:
    """How depth is searched at inference and training time (not part of the weights).

    coarse_planes: M at the coarsest level; residual_planes: M at every finer level;
    pixel_interval: residual plane spacing in pixels along the epipolar line;
    refine_passes: extra residual passes at the finest level, each around the previous one's
    depth (0: the paper's one pass per level);
    inverse_depth: coarse planes uniform in 1/depth (None: as the network was trained, see
    ``NetworkConfig.coarse_spacing``); confidence_mode: ``finest`` (mass near
    the expected depth at the finest level), ``product`` (times the upsampled coarser ones) or
    ``photometric`` (``finest``'s combined with the NCC score of the final depth,
    ``inference.photometric.photometric_confidence``: about the probability of being within
    1 %; the default from session 24, it ranks errors better on the training projects and
    the synthetic views, ``benchmarks/results_confidence.md``; ``finest`` where the
    photometric step is off);
    coarse_window: at inference, the coarsest level's depth is the expectation over the planes
    within this many of its most probable one (``network.model.mode_expectation``; 0: over all
    planes, the paper's soft argmax, which training always uses); far_planes: at inference,
    the coarse planes reach this many of their spacings beyond the far end of the depth range
    (``network.hypotheses.far_end_beyond``; 0: they end at it, as training does unless
    ``aacvp train --far-planes``; 2 from session 19: the training projects chose it,
    ``benchmarks/results_depth_settings.md``); photometric: after the finest level, a short
    NCC search around the depth (``inference.photometric``; on from session 23: the training
    projects chose it, ``benchmarks/results_depth_settings.md``; the fast preset leaves it
    off); plane_motion: at inference, more coarse planes (a multiple of 8, at most
    ``max_coarse_planes``) where ``coarse_planes`` of them would move a pixel's projection in
    the sources by more than this many pixels of the coarse level from plane to plane
    (median, ``network.hypotheses.coarse_plane_motion``; 0: always ``coarse_planes``); the
    range's far end is that of ``coarse_planes`` planes either way.
    """

    coarse_planes: int = 48
    residual_planes: int = 8
    pixel_interval: float = 1.0
    refine_passes: int = 0
    inverse_depth: bool | None = None
    confidence_mode: str = "photometric"
    coarse_window: int = 0
    far_planes: float = 2.0
    photometric: bool = True
    plane_motion: float = 0.0
    max_coarse_planes: int = 192

    def to_dict(self) -> dict:
        """The fields; ``refine_passes``, ``coarse_window``, ``far_planes``, ``photometric``
        and ``plane_motion`` only when not 0 (False), ``max_coarse_planes`` only with
        ``plane_motion``, so that the runs made before they existed keep their config hash;
        without the photometric step the ``photometric`` confidence is ``finest``'s."""
        fields = asdict(self)
        if fields["confidence_mode"] == "photometric" and not self.photometric:
            fields["confidence_mode"] = "finest"
        if not self.plane_motion:
            del fields["max_coarse_planes"]
        for name in ("refine_passes", "coarse_window", "far_planes", "photometric",
                     "plane_motion"):
            if not fields[name]:
                del fields[name]
        return fields

    def for_network(self, network: NetworkConfig) -> DepthConfig:
        """This config with ``inverse_depth`` filled in from how ``network`` was trained."""
        if self.inverse_depth is not None:
            return self
        return replace(self, inverse_depth=network.coarse_spacing == "inverse")


@dataclass(frozen=True)
class FusionConfig:
    """Geometric-consistency fusion of the depth maps on disk (``aacvp fuse``).

    min_conf: pixels with a lower confidence are not used (as seeds nor as support);
    min_texture: nor pixels whose grey level varies less than this (standard deviation over
    5 x 5 pixels, grey levels 0-255; 0: off); max_color_diff: a neighbour agrees only if its
    (3 x 3-smoothed) grey level of the point is within this of the reference's (None: off);
    max_image_error: images whose sparse points reproject with a larger mean error (pixels) are
    left out (None: ``max(1, 3 x`` the project's median image``)``; inf: keep every image);
    max_reproj: largest round-trip reprojection error in reference pixels of a consistent
    neighbour; max_depth_diff: largest relative depth difference of that round trip;
    min_views: consistent neighbours a pixel needs (lowered, with a warning, when fewer
    neighbours exist); num_neighbours: neighbours checked per reference (best covisibility
    first); voxel: optional voxel size (scene units) of the final downsampling; mask_dir:
    optional folder of per-image masks (``<name>.png``, white = keep); filtered_depth: also write
    ``filtered/<name>.pfm``; write_masks: write ``masks/<name>.png``; preview: render
    ``preview/<cloud stem>.png`` from the first camera.
    """

    min_conf: float = 0.1
    min_texture: float = 1.5
    max_color_diff: float | None = None
    max_image_error: float | None = None
    max_reproj: float = 1.0
    max_depth_diff: float = 0.01
    min_views: int = 3
    num_neighbours: int = 10
    voxel: float | None = None
    mask_dir: str | None = None
    filtered_depth: bool = False
    write_masks: bool = True
    preview: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


_FUSION = FusionConfig()


@dataclass(frozen=True)
class MvsnetExportConfig:
    """The MVSNet layout of a project (``aacvp export mvsnet``).

    num_src: sources per reference in ``pair.txt``; depth_range: override of every reference's
    range; num_depth: ``DEPTH_NUM`` of the cameras (``DEPTH_INTERVAL`` is the range over
    ``num_depth - 1``); colmap_pixels: keep COLMAP's K (pixel centres at +0.5) instead of
    MVSNet's integer centres.
    """

    num_src: int = 10
    depth_range: tuple[float, float] | None = None
    num_depth: int = 192
    colmap_pixels: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ColmapExportConfig:
    """The COLMAP dense workspace of a run's depth maps (``aacvp export colmap``).

    min_conf, num_neighbours and mask_dir as in :class:`FusionConfig` (and its defaults):
    depth below ``min_conf`` or outside the masks is written as 0, ``num_neighbours`` per image
    go into ``patch-match.cfg``; sfm_pixels: keep the sparse model's K (pixel centres at +0.5)
    instead of moving the principal point by -0.5 for COLMAP's dense code.
    """

    min_conf: float = _FUSION.min_conf
    num_neighbours: int = _FUSION.num_neighbours
    mask_dir: str | None = _FUSION.mask_dir
    sfm_pixels: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class MeshConfig:
    """Screened Poisson surface of a fused cloud (``aacvp mesh``).

    depth: octree depth (detail; memory grows about 4x a level); trim: the vertices in this
    lowest density quantile are removed (0 keeps all).
    """

    depth: int = 9
    trim: float = 0.05

    def to_dict(self) -> dict:
        return asdict(self)


#: Procedural scene families (``data.synthetic.generate_scene``): ``clutter``, a room or
#: backdrop full of objects, wide-angle cameras; ``object``, one compound object on a black
#: background (or a floor), long lenses on a ring around it; ``facade``, the clutter family with
#: nothing near the lens and no far backdrop, so that its depth ranges (about 2-8x) are those of
#: photographed rooms and buildings. Each name maps to the one line ``aacvp synth --family``
#: prints for it.
SYNTH_FAMILIES = {
    "clutter": "a room full of objects, wide lenses",
    "object": "one object on black, long lenses on a ring",
    "facade": "rooms and buildings with nothing near the lens",
}


@dataclass(frozen=True)
class SynthConfig:
    """Procedural scenes with exact depth, written as COLMAP projects (``aacvp synth``).

    scenes: how many (``OUT/scene_0000``, ...); views: views per scene; size: ``(W, H)``;
    seed: the first scene's (+1 each); supersample: colour rays per pixel side (1-4,
    anti-aliasing); image_format: ``png`` or ``jpg`` (quality 95); depth_format: ``pfm``
    (float32) or ``png16`` (16-bit PNG + scale); family: one of ``SYNTH_FAMILIES``; jobs: worker
    processes (not part of the scenes).
    """

    scenes: int = 1
    views: int = 8
    size: tuple[int, int] = (160, 128)
    seed: int = 0
    supersample: int = 2
    image_format: str = "png"
    depth_format: str = "pfm"
    family: str = "clutter"
    jobs: int = 1

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class InferenceConfig:
    """How depth maps of a project are computed (``aacvp depth`` / ``aacvp reconstruct``).

    max_size: longest image side used (images are scaled with ``K``, never cropped);
    levels: pyramid levels above the finest (None: auto, the coarsest short side 64-128 px);
    num_src: source views per reference; precision: ``auto``, ``bf16`` or ``fp32``;
    max_memory_gb: memory budget of the cost volumes plus the feature cache (None: 2 GB on the
    CPU, 60 % of the free memory of a CUDA GPU, at most 24 GB); tile: tile side in
    pixels at every level larger than it (None: from ``max_memory_gb``); depth_range: override
    of every reference's range; device / threads: where it runs (not part of the results' hash).
    """

    max_size: int = 1600
    levels: int | None = None
    num_src: int = 4
    precision: str = "auto"
    max_memory_gb: float | None = None
    tile: int | None = None
    depth_range: tuple[float, float] | None = None
    device: str = "auto"
    threads: int | None = None
    depth: DepthConfig = DepthConfig()

    def to_dict(self) -> dict:
        return asdict(self)


#: Named presets of ``--preset``; explicit options override them.
INFERENCE_PRESETS: dict[str, InferenceConfig] = {
    "fast": InferenceConfig(max_size=1024, num_src=3,
                            depth=DepthConfig(coarse_planes=32, photometric=False)),
    "default": InferenceConfig(),
    "quality": InferenceConfig(max_size=2400, num_src=5, precision="fp32"),
}


def inference_preset(name: str) -> InferenceConfig:
    """The preset called ``name``; ``ValueError`` naming the presets otherwise."""
    if name not in INFERENCE_PRESETS:
        raise ValueError(f"unknown preset {name!r}; use one of {', '.join(INFERENCE_PRESETS)}")
    return INFERENCE_PRESETS[name]
