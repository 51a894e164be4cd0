"""``aacvp train``: train AACVP-MVSNet on synthetic scenes (CPU or GPU)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import console, make_progress
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import DeviceOpt, PhotometricOpt, ThreadsOpt
from aacvp_cli.config import parse_size
from aacvp_cli.errors import InputError
from aacvp_cli.training.config import TrainConfig

#: The defaults of the training options (the CLI never restates them).
TRAIN = TrainConfig(out_dir=Path("runs/train"), cache_dir=Path("cache/synthetic"))


@handle_errors
def train_command(
    out: Annotated[Path, typer.Option("--out", "-o", help="Run folder (checkpoints, log).")
                   ] = TRAIN.out_dir,
    cache: Annotated[Path, typer.Option("--cache", help="Synthetic scene cache folder.")
                     ] = TRAIN.cache_dir,
    iterations: Annotated[int, typer.Option("--iterations", min=1)] = TRAIN.iterations,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = TRAIN.batch_size,
    lr: Annotated[float, typer.Option("--lr", min=0.0)] = TRAIN.lr,
    levels: Annotated[int, typer.Option("--levels", min=1, help="Pyramid levels above the finest.")
                      ] = TRAIN.levels,
    views: Annotated[int, typer.Option("--views", min=2, help="Views per sample (ref + sources).")
                     ] = TRAIN.num_views,
    size: Annotated[str, typer.Option("--size", help="Sample size WxH.")
                    ] = "x".join(map(str, TRAIN.size)),
    scenes: Annotated[int, typer.Option("--scenes", min=0, help="Synthetic training scenes.")
                      ] = TRAIN.train_scenes,
    object_scenes: Annotated[int, typer.Option(
        "--object-scenes", min=0, help="Single-object scenes (one object on black, long lenses "
        "on a ring, half of them nearly texture-less) added to the synthetic ones.")
    ] = TRAIN.object_scenes,
    facade_scenes: Annotated[int, typer.Option(
        "--facade-scenes", min=0, help="Scenes of rooms and buildings with nothing near the lens "
        "(depth ranges of about 2-8x, as photographs have) added to the synthetic ones.")
    ] = TRAIN.facade_scenes,
    precision: Annotated[str, typer.Option("--precision", help="auto (bf16 where the CPU or GPU "
                         "runs it natively), bf16 or fp32.")] = TRAIN.precision,
    val_every: Annotated[int, typer.Option("--val-every", min=1)] = TRAIN.val_every,
    val_scenes: Annotated[int, typer.Option("--val-scenes", min=1)] = TRAIN.val_scenes,
    checkpoint_minutes: Annotated[float, typer.Option("--checkpoint-minutes", min=0.1)
                                  ] = TRAIN.checkpoint_minutes,
    seed: Annotated[int, typer.Option("--seed")] = TRAIN.seed,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from OUT/last.pt.")] = False,
    init: Annotated[Path | None, typer.Option(
        "--init", help="Start from these weights (the shipped ones, say); new optimizer.")] = None,
    max_minutes: Annotated[float | None, typer.Option(
        "--max-minutes", min=0.1, help="Stop after this wall time (checkpoint saved).")] = None,
    project: Annotated[list[Path] | None, typer.Option(
        "--project", help="Also train on this COLMAP project (repeatable): supervised by its "
        "sparse points, or by dense depth with --gt-depth.")] = None,
    pseudo_labels: Annotated[list[Path] | None, typer.Option(
        "--pseudo-labels", help="A run folder per --project (same order) whose filtered/ depth "
        "(aacvp fuse --filtered-depth) supervises that project instead of its sparse points.")
    ] = None,
    real_share: Annotated[float, typer.Option(
        "--real-share", min=0.0, max=1.0,
        help="Share of batches drawn from the --project projects (sparse points or "
        "pseudo-labels).")] = 0.25,
    photometric: PhotometricOpt = TRAIN.photometric,
    gt_depth: Annotated[Path | None, typer.Option(
        "--gt-depth", help="Ground-truth depth folder of a single --project (PFM or 16-bit "
        "PNG); it is then sampled like a synthetic scene.")] = None,
    gt_scale: Annotated[float | None, typer.Option(
        "--gt-scale", help="16-bit PNG units per metre (default: depth_scale.json).")] = None,
    mvsnet: Annotated[Path | None, typer.Option(
        "--mvsnet", help="Also train on MVSNet/DTU/BlendedMVS scans (a scan or a folder).")] = None,
    loss_units: Annotated[str, typer.Option(
        "--loss-units", help="Depth error unit of the loss: planes (each level's own plane "
        "spacing), relative (percent of depth) or range (the old linear coarse spacing).")
    ] = TRAIN.loss_units,
    min_visible: Annotated[int, typer.Option(
        "--min-visible", min=0, help="Supervise dense ground truth (synthetic scenes, --gt-depth, "
        "--mvsnet) only where at least this many of the sample's sources see the pixel; sparse "
        "points are kept (0: every pixel with depth).")] = TRAIN.min_visible,
    min_visible_from: Annotated[float, typer.Option(
        "--min-visible-from", help="Apply --min-visible only to the pixels "
        "at least this far into the depth range (in 1/depth: 0 the near end, 1 the far end; "
        "0: every pixel).")] = TRAIN.min_visible_from,
    coarse_ce: Annotated[float, typer.Option(
        "--coarse-ce", min=0.0, help="Weight of the cross-entropy of the coarse planes' "
        "probabilities against the true depth's plane, added to the depth loss (0: off).")
    ] = TRAIN.coarse_ce,
    grad_clip: Annotated[float, typer.Option(
        "--grad-clip", help="Clip every update's gradient to this "
        "norm (synthetic batches' median norm is about 25 at the shipped weights).")
    ] = TRAIN.grad_clip,
    coarse_planes: Annotated[int, typer.Option(
        "--coarse-planes", help="Planes of the coarse sweep in training; infer with the "
        "same count (`aacvp depth --planes C,8`).")] = TRAIN.coarse_planes,
    plane_motion: Annotated[float, typer.Option(
        "--plane-motion", metavar="PIXELS", help="Add coarse planes (up to 192) to a batch "
        "whose sources would see a pixel move more than this many coarse-level pixels from "
        "plane to plane; infer with the same `aacvp depth --plane-motion` (0: off).")
    ] = TRAIN.plane_motion,
    far_planes: Annotated[float, typer.Option(
        "--far-planes", help="Let the coarse planes reach this many plane "
        "spacings beyond the far end of each depth range, as `aacvp depth --far-planes` does "
        "at inference (at most 5x it; 0: they end there).")] = TRAIN.far_planes,
    pose_noise: Annotated[float, typer.Option(
        "--pose-noise", help="Train with the sources' poses slightly wrong, as SfM and SLAM "
        "poses are: each sample turns every source camera by a random rotation that moves its "
        "image by up to this many pixels (root mean square; 0: exact poses).")
    ] = TRAIN.pose_noise,
    relight: Annotated[float, typer.Option(
        "--relight", help="Train with the light changing between views, as photographs taken "
        "hours apart have it: each view gets its own smooth gain field, tint and soft shadow "
        "edge, log gains of about this standard deviation (0.3 is strong; 0: off).")
    ] = TRAIN.relight,
    coarse_spacing: Annotated[str, typer.Option(
        "--coarse-spacing", help="Coarse planes uniform in inverse depth or in depth "
        "(recorded in the checkpoint, used again at inference).")
    ] = TRAIN.network.coarse_spacing,
    level_norms: Annotated[bool, typer.Option(
        "--level-norms/--shared-norms", help="Separate BatchNorm statistics for the coarse "
        "sweep and the residual levels.")] = TRAIN.network.level_norms,
    source_weights: Annotated[bool, typer.Option(
        "--source-weights/--mean-sources", help="Weight each source per pixel in the cost "
        "volume by a small learned network (starts as the plain mean when --init has none).")
    ] = TRAIN.network.source_weights,
    features: Annotated[str, typer.Option(
        "--features", help="Feature extractor channels: paper, or light (3.6x fewer "
        "multiply-adds; start it from a file of python -m aacvp_cli.training.distill).")
    ] = TRAIN.network.feature_layout,
    layout: Annotated[str, typer.Option(
        "--layout", help="Memory layout (the same results): auto, ncdhw, volumes (NDHWC cost "
        "volumes) or all (NHWC features too); auto is volumes in float32 on the CPU, where it "
        "is measured fastest (benchmarks/bench_train.py), else ncdhw.")] = TRAIN.layout,
    keep_checkpoints: Annotated[bool, typer.Option(
        "--keep-checkpoints", help="Keep every validated checkpoint (iter_NNNNNN.pt).")
    ] = TRAIN.keep_checkpoints,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
) -> None:
    """Train on procedural scenes with exact depth; checkpoints go to OUT (last.pt, best.pt)."""
    from aacvp_cli.training.run import RealData, run_training

    if precision not in ("auto", "bf16", "fp32"):
        raise InputError(f"--precision must be auto, bf16 or fp32, not {precision!r}.")
    cfg = TrainConfig(
        out_dir=out, cache_dir=cache, iterations=iterations, batch_size=batch_size, lr=lr,
        levels=levels, num_views=views, size=parse_size(size), precision=precision,
        checkpoint_minutes=checkpoint_minutes, val_every=val_every, val_scenes=val_scenes,
        seed=seed, device=device, train_scenes=scenes, object_scenes=object_scenes,
        facade_scenes=facade_scenes,
        max_minutes=max_minutes,
        init_weights=init, loss_units=loss_units, keep_checkpoints=keep_checkpoints,
        coarse_ce=coarse_ce, min_visible=min_visible, min_visible_from=min_visible_from,
        far_planes=far_planes, pose_noise=pose_noise, relight=relight, layout=layout,
        grad_clip=grad_clip,
        coarse_planes=coarse_planes, plane_motion=plane_motion,
        real_share=real_share if project and gt_depth is None else 0.0,
        photometric=photometric,
        network=_network(coarse_spacing, level_norms, source_weights, features),
    )
    data = RealData(tuple(project or ()), tuple(pseudo_labels or ()), gt_depth, gt_scale,
                    mvsnet)
    result = run_training(cfg, data, resume, threads, progress=lambda stage: _bar(iterations),
                          status=console.status, on_note=console.print)
    if result.best.is_file():
        console.print(f"best checkpoint: {result.best}\nloss curve: {result.curve}")
    else:  # stopped (--max-minutes) before the first validation: no best.pt yet
        console.print(f"no validation ran yet (--val-every); last checkpoint: "
                      f"{result.best.with_name('last.pt')}\nloss curve: {result.curve}")


@contextmanager
def _bar(iterations: int) -> Iterator:
    """The training bar: iterations done, loss, s/it, learning rate and the last validation."""
    with make_progress() as progress:
        task = progress.add_task("training", total=iterations, status="")

        def on_step(info: dict) -> None:
            status = f"loss {info['loss']:.3f}  {info['seconds']:.2f} s/it  lr {info['lr']:.1e}"
            if "val" in info:
                status += f"  val AbsRel {info['val']['abs_rel']:.4f}"
            progress.update(task, completed=info["iteration"], status=status)

        yield on_step


def _network(coarse_spacing: str, level_norms: bool, source_weights: bool, features: str):
    """The network of a fresh run; each option is checked under its own name."""
    from aacvp_cli.config import COARSE_SPACINGS, FEATURE_LAYOUTS, NetworkConfig

    if features not in FEATURE_LAYOUTS:
        raise InputError(f"--features must be one of {', '.join(FEATURE_LAYOUTS)}, not "
                         f"{features!r}.")
    if coarse_spacing not in COARSE_SPACINGS:
        raise InputError(f"--coarse-spacing must be one of {', '.join(COARSE_SPACINGS)}, not "
                         f"{coarse_spacing!r}.")
    return NetworkConfig(coarse_spacing=coarse_spacing, level_norms=level_norms,
                         source_weights=source_weights, feature_layout=features)


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)
