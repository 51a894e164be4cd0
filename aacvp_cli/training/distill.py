"""Distil the light feature extractor from a paper-layout checkpoint (issue "Speed").

The student is the teacher's network with ``feature_layout="light"`` (``config.FEATURE_LAYOUTS``:
the same 8 conv layers and attention, 3.6x fewer multiply-adds): every weight outside the
feature extractor is copied from the teacher, and the extractor alone is trained to give the
teacher's features, ``(N, 16, H / 2**l, W / 2**l)`` at every pyramid level ``l``, on random
crops of the training cache's images (``cache/*.npz``, ``images`` (V, H, W, 3) uint8). The
loss is the mean absolute difference per level divided by the teacher's mean absolute
feature of that level, so every level weighs the same and 1.0 means "no better than zero
features". Held-out score: the same loss on centre crops of the first views of the cache's
``val/`` scenes (never trained on). The file it writes is a checkpoint like any other
(``--weights``, ``aacvp train --features light --init``, which then fine-tunes it end to end),
with a ``distill`` record; ``--resume`` goes on from it (optimizer included). OUT holds the
last state (what ``--resume`` needs); ``OUT_best.pt`` beside it the state with the lowest
held-out score so far (``best_path``), the one to fine-tune or ship: at a learning rate that
bounces, the last state can be far from the best.

Usage: ``python -m aacvp_cli.training.distill OUT --teacher W --cache DIR [--iterations N]
[--minutes M] [--batch-size 4] [--crop 256x192] [--levels 2] [--lr 1e-3] [--precision auto]
[--val-every 100] [--threads 2] [--seed 0] [--resume]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.config import parse_size
from aacvp_cli.errors import InputError
from aacvp_cli.network.checkpoint import (
    file_sha256,
    model_from_payload,
    read_checkpoint,
    save_checkpoint,
)
from aacvp_cli.network.fast_inference import PRECISIONS, resolve_precision
from aacvp_cli.network.model import AACVPMVSNet

STUDENT_LAYOUT = "light"


@dataclass(frozen=True)
class DistillConfig:
    """iterations: steps in all (a resumed run counts on); minutes: stop earlier after this
    long (None: no limit); batch_size: crops per step, each from a random view of a random
    scene; crop: (width, height), multiples of ``2**levels``; levels: pyramid levels below
    full resolution (features at levels + 1 scales); lr: Adam's, halved at 60 % and 85 % of
    the iterations (as ``aacvp train`` does); precision: ``auto`` / ``bf16`` /
    ``fp32`` for both networks' forward passes; checkpoint_minutes: how often OUT is written;
    val_scenes: held-out ``val/`` scenes; val_every: steps between their scores (and at every
    checkpoint and the end)."""

    iterations: int = 2000
    minutes: float | None = None
    batch_size: int = 4
    crop: tuple[int, int] = (256, 192)
    levels: int = 2
    lr: float = 1e-3
    precision: str = "auto"
    seed: int = 0
    checkpoint_minutes: float = 5.0
    val_scenes: int = 8
    val_every: int = 100


def best_path(out: Path) -> Path:
    """Where the best held-out state of the run writing ``out`` goes: ``OUT_best.pt``."""
    out = Path(out)
    return out.with_name(f"{out.stem}_best{out.suffix}")


def student_from(teacher: AACVPMVSNet) -> AACVPMVSNet:
    """The teacher's network with the light extractor and every other weight copied.

    The light extractor starts as the teacher's pruned: each conv layer keeps the output
    channels with the largest weight norms (over the inputs kept before it); the attention
    layer, the same size in both, is copied. On the shipped file this starts the held-out
    feature loss at 0.84 (0.53 after 10 steps); fresh weights give features near zero, where
    it stayed at 1.000 for 10 steps, and pruned weights scaled up by the ratio of input
    channels start at 13.
    """
    if teacher.config.feature_layout == STUDENT_LAYOUT:
        raise InputError("The teacher already has the light feature extractor; give a "
                         "paper-layout file as --teacher.")
    student = AACVPMVSNet(dataclasses.replace(teacher.config, feature_layout=STUDENT_LAYOUT))
    shared = {k: v for k, v in teacher.state_dict().items() if not k.startswith("features.")}
    missing, unexpected = student.load_state_dict(shared, strict=False)
    assert not unexpected and all(k.startswith("features.") for k in missing), missing
    convs = [(t, s) for t, s in zip(teacher.features.convs, student.features.convs, strict=True)
             if isinstance(t, torch.nn.Conv2d)]
    kept_in = torch.arange(convs[0][0].in_channels)
    with torch.no_grad():
        for t, s in convs:
            weight = t.weight[:, kept_in]
            kept_out = weight.flatten(1).norm(dim=1).topk(s.out_channels).indices.sort().values
            s.weight.copy_(weight[kept_out])
            s.bias.copy_(t.bias[kept_out])
            kept_in = kept_out
    student.features.attention.load_state_dict(teacher.features.attention.state_dict())
    return student


def cache_files(cache: Path) -> tuple[list[Path], list[Path]]:
    """Training scenes (``cache/*.npz``, links followed) and held-out ones (``cache/val/``)."""
    train = sorted(p for p in Path(cache).glob("*.npz") if p.is_file())
    val = sorted(p for p in (Path(cache) / "val").glob("*.npz") if p.is_file())
    if not train:
        raise InputError(f"No training scenes (*.npz) in {cache}; fill the cache first "
                         "(aacvp train --cache DIR fills it).")
    return train, val


def crop_images(files: list[Path], count: int, crop: tuple[int, int],
                rng: np.random.Generator | None) -> torch.Tensor:
    """``count`` crops of one view each: random scene, view and window with ``rng``, else the
    first view's centre of ``files[i]``. Returns (count, 3, h, w) float in [0, 1]."""
    width, height = crop
    out = []
    for i in range(count):
        path = files[rng.integers(len(files))] if rng is not None else files[i]
        with np.load(path) as arrays:
            images = arrays["images"]
        view = int(rng.integers(len(images))) if rng is not None else 0
        image = images[view]
        h, w = image.shape[:2]
        if h < height or w < width:
            raise InputError(f"{path} has {w}x{h} images, smaller than the {width}x{height} "
                             "crop; pass a smaller --crop.")
        y = int(rng.integers(h - height + 1)) if rng is not None else (h - height) // 2
        x = int(rng.integers(w - width + 1)) if rng is not None else (w - width) // 2
        out.append(torch.from_numpy(image[y:y + height, x:x + width].copy()))
    return torch.stack(out).permute(0, 3, 1, 2).float().div_(255.0)


def learning_rate(cfg: DistillConfig, iteration: int) -> float:
    """``cfg.lr``, halved from 60 % and again from 85 % of ``cfg.iterations``."""
    done = iteration / max(cfg.iterations, 1)
    return cfg.lr * (0.5 if done >= 0.6 else 1.0) * (0.5 if done >= 0.85 else 1.0)


def feature_loss(student: AACVPMVSNet, targets: list[torch.Tensor], images: torch.Tensor,
                 levels: int) -> torch.Tensor:
    """Mean over the levels of mean |student - teacher| / mean |teacher| (a scalar)."""
    feats = student.pyramid_features(images, levels)
    terms = [(s - t).abs().mean() / t.abs().mean().clamp_min(1e-6)
             for s, t in zip(feats, targets, strict=True)]
    return torch.stack(terms).mean()


def teacher_features(teacher: AACVPMVSNet, images: torch.Tensor, levels: int):
    with torch.no_grad():
        return teacher.pyramid_features(images, levels)


def held_out_crops(teacher: AACVPMVSNet, val_files: list[Path],
                   cfg: DistillConfig) -> tuple | None:
    """The centre crops of up to ``cfg.val_scenes`` held-out scenes and the teacher's
    features of them, ``(images, features)``, which every held-out score compares against
    (None without held-out scenes)."""
    if not val_files or not cfg.val_scenes:
        return None
    images = crop_images(val_files, min(cfg.val_scenes, len(val_files)), cfg.crop, None)
    return images, teacher_features(teacher, images, cfg.levels)


def validate(student: AACVPMVSNet, held_out: tuple | None, levels: int) -> float | None:
    """The feature loss on the held-out ``(images, teacher features)`` (None without any)."""
    if held_out is None:
        return None
    images, targets = held_out
    with torch.no_grad():
        return float(feature_loss(student, targets, images, levels))


def distill_features(teacher_path: Path, cache: Path, out: Path, cfg: DistillConfig,
                     resume: bool = False, on_step=None) -> dict:
    """Train the light extractor (see the module docstring) and write it to ``out``.

    ``on_step(info)`` is called after each step with ``iteration``, ``loss``, ``seconds`` and,
    at held-out scores, ``val``. Returns the ``distill`` record written with the file; its
    ``best`` is ``[iteration, score]`` of the state in ``best_path(out)`` (None without
    held-out scenes, and then no such file).
    """
    width, height = cfg.crop
    if width % 2 ** cfg.levels or height % 2 ** cfg.levels:
        raise InputError(f"--crop {width}x{height} must be a multiple of {2 ** cfg.levels} "
                         f"on both sides for {cfg.levels} levels.")
    teacher = model_from_payload(read_checkpoint(teacher_path), teacher_path).eval()
    train_files, val_files = cache_files(cache)
    student = student_from(teacher).eval()  # no BatchNorm in the extractor: mode is moot
    amp = resolve_precision(cfg.precision, "cpu")
    teacher.amp_dtype = student.amp_dtype = amp
    for p in student.parameters():
        p.requires_grad_(False)
    params = list(student.features.parameters())
    for p in params:
        p.requires_grad_(True)
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    record = {"teacher": str(teacher_path), "teacher_sha256": file_sha256(teacher_path),
              "iterations": 0, "losses": [], "val": [], "best": None,
              "config": dataclasses.asdict(cfg)}
    if resume and Path(out).exists():
        payload = read_checkpoint(out)
        if "distill" not in payload:
            raise InputError(f"{out} is not a file of aacvp_cli.training.distill; "
                             "cannot --resume it.")
        student.load_state_dict(model_from_payload(payload, out).state_dict())
        optimizer.load_state_dict(payload["distill_optimizer"])
        record = {"best": None, **payload["distill"], "config": dataclasses.asdict(cfg)}
    held_out = held_out_crops(teacher, val_files, cfg)
    rng = np.random.default_rng(cfg.seed + record["iterations"])
    start = last_save = time.monotonic()

    def save() -> None:
        save_checkpoint(out, student, {"distill": record,
                                       "distill_optimizer": optimizer.state_dict()})

    def score() -> float | None:
        """Score the held-out crops, record it, and write the best state when it is one."""
        value = validate(student, held_out, cfg.levels)
        record["val"].append([record["iterations"], value])
        if value is not None and (record["best"] is None or value < record["best"][1]):
            record["best"] = [record["iterations"], value]
            save_checkpoint(best_path(out), student, {"distill": record})
        return value

    if not record["val"]:
        score()

    while record["iterations"] < cfg.iterations:
        if cfg.minutes is not None and time.monotonic() - start > 60 * cfg.minutes:
            break
        tick = time.monotonic()
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(cfg, record["iterations"])
        images = crop_images(train_files, cfg.batch_size, cfg.crop, rng)
        targets = teacher_features(teacher, images, cfg.levels)
        loss = feature_loss(student, targets, images, cfg.levels)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        record["iterations"] += 1
        record["losses"].append(loss.item())
        info = {"iteration": record["iterations"], "loss": record["losses"][-1],
                "seconds": time.monotonic() - tick}
        done = record["iterations"] >= cfg.iterations
        due = time.monotonic() - last_save > 60 * cfg.checkpoint_minutes
        if done or due or record["iterations"] % max(cfg.val_every, 1) == 0:
            info["val"] = score()
        if due:
            save()
            last_save = time.monotonic()
        if on_step is not None:
            on_step(info)
    if record["val"][-1][0] != record["iterations"]:  # stopped by --minutes
        score()
    save()  # the last state, whether the iterations or --minutes ended the loop
    return record


def _crop(text: str) -> tuple[int, int]:
    try:
        return parse_size(text, "--crop")
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--teacher", type=Path, required=True)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--iterations", type=int, default=DistillConfig.iterations)
    parser.add_argument("--minutes", type=float, default=None)
    parser.add_argument("--batch-size", type=int, default=DistillConfig.batch_size)
    parser.add_argument("--crop", type=_crop, default=DistillConfig.crop)
    parser.add_argument("--levels", type=int, default=DistillConfig.levels)
    parser.add_argument("--lr", type=float, default=DistillConfig.lr)
    parser.add_argument("--precision", default=DistillConfig.precision,
                        choices=PRECISIONS)
    parser.add_argument("--val-every", type=int, default=DistillConfig.val_every)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=DistillConfig.seed)
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = DistillConfig(iterations=args.iterations, minutes=args.minutes,
                        batch_size=args.batch_size, crop=args.crop, levels=args.levels,
                        lr=args.lr, precision=args.precision, seed=args.seed,
                        val_every=args.val_every)

    def report(info: dict) -> None:
        line = f"{info['iteration']} loss {info['loss']:.4f} {info['seconds']:.2f} s"
        if info.get("val") is not None:
            line += f" val {info['val']:.4f}"
        print(line, flush=True)

    try:
        record = distill_features(args.teacher, args.cache, args.out, cfg, args.resume, report)
    except InputError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {record['iterations']} iterations, held-out feature loss "
          f"{record['val'][0][1]} -> {record['val'][-1][1]}")
    if record["best"] is not None:
        print(f"best held-out state: {best_path(args.out)} (iteration {record['best'][0]}, "
              f"{record['best'][1]:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
