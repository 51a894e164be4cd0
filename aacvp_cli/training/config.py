"""The configuration of a training run (light: no torch, so the CLI can read its defaults)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from aacvp_cli.config import DepthConfig, NetworkConfig, check_far_planes, check_plane_motion
from aacvp_cli.errors import InputError

LOSS_UNITS = ("planes", "relative", "range")
#: Memory layouts of training (the same results): ``ncdhw`` PyTorch's default everywhere,
#: ``volumes`` NDHWC cost volumes and 3D U-Net (features NCHW), ``all`` NHWC features too,
#: ``auto`` ``volumes`` for float32 on the CPU (1.3x faster per iteration on an AVX2 EPYC,
#: benchmarks/results_train.md), ``ncdhw`` elsewhere (bfloat16 and GPUs: not measured).
LAYOUTS = ("auto", "ncdhw", "volumes", "all")
#: Relative depth difference within a 2x2 block that still counts as one surface at the coarser
#: level. 1 % dropped 45 % of coarse pixels of synthetic scenes (every slanted surface); real
#: depth edges are larger than 5 % (94 % of coarse pixels survive it).
GT_BLOCK_TOLERANCE = 0.05
#: Gradient norm that every update is clipped to (training's default, and adaptation's).
GRAD_CLIP = 10.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs; written to ``<out>/train_config.json``."""

    out_dir: Path
    cache_dir: Path
    iterations: int = 20000
    batch_size: int = 4
    lr: float = 1e-3
    lr_milestones: tuple[float, ...] = (0.6, 0.85)  # fractions of ``iterations``
    lr_gamma: float = 0.5
    levels: int = 1
    num_views: int = 3
    size: tuple[int, int] = (160, 128)
    scene_views: int = 8
    precision: str = "auto"  # auto: bf16 where the device runs it natively
    checkpoint_minutes: float = 5.0
    val_every: int = 250
    val_scenes: int = 16
    train_scenes: int = 2000
    object_scenes: int = 0  # single-object scenes (``family="object"``) added to the cache
    facade_scenes: int = 0  # narrow-range scenes (``family="facade"``) added to the cache
    max_minutes: float | None = None  # stop (and save) after this wall time
    init_weights: Path | None = None  # start a new run from these weights (fresh optimizer)
    keep_checkpoints: bool = False  # also keep every validated checkpoint as iter_NNNNNN.pt
    seed: int = 0
    device: str = "cpu"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    real_share: float = 0.0  # share of batches drawn from the sparse real projects
    photometric: float = 0.0  # weight of the photometric loss on real batches (0: off)
    smoothness: float = 1e-3  # weight of edge-aware smoothness with the photometric loss
    loss_units: str = "planes"  # see training.losses
    gt_tolerance: float = GT_BLOCK_TOLERANCE  # coarse ground truth: 2x2 blocks within this
    min_visible: int = 0  # dense ground truth only where that many sources see it (0: all)
    min_visible_from: float = 0.0  # ... only from this position in the range (1/depth; 0: all)
    coarse_ce: float = 0.0  # weight of the coarse planes' cross-entropy (losses.py; 0: off)
    far_planes: float = 0.0  # coarse planes this many spacings beyond the range (hypotheses.py)
    pose_noise: float = 0.0  # sources' pose error, up to this many pixels (data/datasets.py)
    relight: float = 0.0  # each view its own light, log gains of this std (data/datasets.py)
    layout: str = "auto"  # memory layout, see LAYOUTS
    grad_clip: float = GRAD_CLIP  # gradient norm each update is clipped to
    coarse_planes: int = DepthConfig.coarse_planes  # planes of the coarse sweep (--planes C,8)
    plane_motion: float = 0.0  # more coarse planes where they move this far (DepthConfig)

    def __post_init__(self):
        if self.coarse_planes < 2:
            raise InputError(f"--coarse-planes must be at least 2, not {self.coarse_planes}.")
        check_plane_motion(self.plane_motion)
        if not self.grad_clip > 0:
            raise InputError(f"--grad-clip must be above 0, not {self.grad_clip}.")
        if not 0.0 <= self.real_share <= 1.0:
            raise InputError(f"--real-share must be between 0 and 1, not {self.real_share}.")
        check_layout(self.layout)
        if not 0.0 <= self.min_visible_from < 1.0:
            raise InputError("--min-visible-from must be at least 0 and below 1, not "
                             f"{self.min_visible_from}.")
        check_far_planes(self.far_planes)
        if not 0.0 <= self.pose_noise <= 20.0:
            raise InputError("--pose-noise must be between 0 and 20 pixels, not "
                             f"{self.pose_noise}.")
        if not 0.0 <= self.relight <= 1.0:
            raise InputError(f"--relight must be between 0 and 1, not {self.relight}.")
        if self.loss_units not in LOSS_UNITS:
            raise InputError(f"loss units must be one of {', '.join(LOSS_UNITS)}, "
                             f"not {self.loss_units!r}.")

    def to_json(self) -> str:
        data = asdict(self)
        data["out_dir"], data["cache_dir"] = str(self.out_dir), str(self.cache_dir)
        data["init_weights"] = str(self.init_weights) if self.init_weights else None
        return json.dumps(data, indent=2)


def check_layout(layout: str) -> None:
    if layout not in LAYOUTS:
        raise InputError(f"--layout must be one of {', '.join(LAYOUTS)}, not {layout!r}.")


def resolve_layout(layout: str, fp32: bool, device_type: str) -> str:
    """``layout`` with ``auto`` replaced: ``volumes`` for float32 on the CPU, else ``ncdhw``."""
    check_layout(layout)
    if layout != "auto":
        return layout
    return "volumes" if fp32 and device_type == "cpu" else "ncdhw"


@dataclass(frozen=True)
class AdaptConfig:
    """minutes: time budget of the fine-tuning; held_out: share of points kept for validation;
    size: (W, H) of the training crops; photometric / smoothness: loss weights (0: off);
    val_every: steps between validations; pseudo_labels: a run folder of this project whose
    ``filtered/`` depth (``aacvp fuse --filtered-depth``) supervises densely instead of the
    training share of the sparse points (None: the points); depth_check: when the adapted
    weights win at the training resolution, also run the depth stage at its own resolution
    on the validation references with both weight files and keep the adapted ones only when
    they win there too; depth_share: share of the batches whose crops come from the images
    at the depth stage's resolution, with its finest pyramid levels (the rest at the training
    resolution, short side twice the crop's)."""

    minutes: float = 10.0
    held_out: float = 0.1
    seed: int = 0
    lr: float = 1e-4
    batch_size: int = 2
    size: tuple[int, int] = (160, 128)
    views: int = 3
    photometric: float = 1.0
    smoothness: float = 1e-3
    val_every: int = 50
    precision: str = "auto"
    device: str = "cpu"
    pseudo_labels: str | None = None
    depth_check: bool = True
    depth_share: float = 0.0
    layout: str = "auto"  # memory layout, see LAYOUTS
