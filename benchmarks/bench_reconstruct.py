"""Benchmark the depth stage (``aacvp reconstruct --no-fuse``) on the CPU.

Run: ``python benchmarks/bench_reconstruct.py [--threads 2] [--views 10] [--weights W]
[--quick] [--out benchmarks/results_reconstruct.md]``. Each case runs in its own subprocess
(peak memory = that process's max RSS). Cases:

- ``conv``: convolution throughput (Conv2d 64->64, Conv3d 16->16; bf16 channels-last, fp32),
  the yardstick of the achieved GFLOP/s;
- ``temple:<precision>``: the first ``--views`` references of ``../shared/data/temple_ring``
  (640x480, 4 sources, default preset) in one run: s/view *warm* (mean after the first two
  references, whose sources are not cached yet; in a whole run each reference brings about one
  new image), the network's share, peak RSS, GFLOP/view (one image's features + all levels'
  volumes and U-Nets, ``torch.utils.flop_counter`` on the meta device), sparse-point check;
- ``scale:<W>x<H>``: one temple reference and its 4 sources upscaled to W x H (cameras too),
  default budget: seconds (5 images' features + all levels), tiles, peak RSS, s per Mpix;
- ``synthetic:<precision>``: ``sample_data/synthetic_room`` (12 views, exact depth): AbsRel.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch
from machine import cpu_name

ROOT = Path(__file__).resolve().parents[1]
TEMPLE = ROOT.parent / "shared" / "data" / "temple_ring"
SYNTHETIC = ROOT / "sample_data" / "synthetic_room"
SCALES = ("640x480", "1280x960", "1600x1200")
SCALE_REF = 10  # index of the temple view used for the scaling cases


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def case_conv() -> dict:
    """GFLOP/s of large 2D / 3D convolutions as the prepared network runs them."""
    out = {}
    shapes = {"conv2d 64->64 3x3 @ 480x640": (torch.nn.Conv2d(64, 64, 3, padding=1),
                                               (1, 64, 480, 640), torch.channels_last),
              "conv3d 16->16 3x3x3 @ 8x240x320": (torch.nn.Conv3d(16, 16, 3, padding=1),
                                                  (1, 16, 8, 240, 320),
                                                  torch.channels_last_3d)}
    with torch.inference_mode():
        for name, (conv, shape, fmt) in shapes.items():
            x = torch.randn(shape).contiguous(memory_format=fmt)
            conv = conv.to(memory_format=fmt)
            flop = 2 * conv.weight.numel() * np.prod(shape[2:])
            for precision in ("bf16", "fp32"):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                    conv(x)  # warm-up: oneDNN picks its kernels
                    seconds = best_of(lambda c=conv, x=x: c(x))
                out[f"{name}, {precision}"] = flop / seconds / 1e9
    return out


def view_gflop(height: int, width: int, levels: int, sources: int = 4) -> float:
    """GFLOP of one reference: one image's feature pyramid + every level's volume and U-Net."""
    from torch.utils.flop_counter import FlopCounterMode

    from aacvp_cli.config import DepthConfig
    from aacvp_cli.network.model import AACVPMVSNet, LevelInputs

    model = AACVPMVSNet().eval().to("meta")
    cfg, mult = DepthConfig(), 2**levels
    hp, wp = -(-height // mult) * mult, -(-width // mult) * mult
    K = torch.tensor([[[0.8 * wp, 0, wp / 2], [0, 0.8 * wp, hp / 2], [0, 0, 1.0]]],
                     device="meta")
    pose = torch.eye(4, device="meta")[None]
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        feats = model.pyramid_features(torch.rand(1, 3, hp, wp, device="meta"), levels)
        for level in range(levels, -1, -1):
            planes = cfg.coarse_planes if level == levels else cfg.residual_planes
            f = feats[level]
            hyp = torch.ones(1, planes, *f.shape[-2:], device="meta")
            model.estimate_level(LevelInputs(f, [f] * sources, K, [K] * sources,
                                             [pose] * sources), hyp)
    return counter.get_total_flops() / 1e9


def _depth_run(project: Path, out: Path, refs, precision: str, weights: Path | None):
    from aacvp_cli import pipeline
    from aacvp_cli.config import InferenceConfig

    scene, out_dir = pipeline.open_project(project, out=out)
    config = InferenceConfig(precision=precision, device="cpu")
    start = time.perf_counter()
    summary = pipeline.depth_maps(scene, out_dir, refs, config, weights)
    run = json.loads((out_dir / "run.json").read_text())
    return summary, run, time.perf_counter() - start


def _warm(run: dict, names: list[str]) -> tuple[float, float]:
    """(s/view, network s/view) after the first two references (``names``: processing order)."""
    rows = [run["references"][n] for n in names][2 if len(names) > 2 else 0 :]
    return (float(np.mean([r["seconds"] for r in rows])),
            float(np.mean([sum(lv["seconds"] for lv in r["levels"]) for r in rows])))


def case_temple(precision: str, views: int, weights: Path | None) -> dict:
    from aacvp_cli.evaluation.sparse import sparse_check

    with tempfile.TemporaryDirectory() as tmp:
        summary, run, wall = _depth_run(TEMPLE, Path(tmp), list(range(views)), precision,
                                        weights)
        warm, network = _warm(run, summary.done)
        sparse = sparse_check(TEMPLE, Path(tmp), skip_missing=True).overall.to_dict()
    levels = run["config"]["levels"]
    return {"precision": summary.precision, "views": len(summary.done), "warm": warm,
            "network": network, "wall": wall, "peak_mb": rss_mb(), "levels": levels,
            "gflop": view_gflop(480, 640, levels), "within_1pct": sparse["within_1pct"],
            "coverage": sparse["coverage"], "failed": len(summary.failed)}


def scaled_project(target: Path, width: int, height: int) -> int:
    """The temple reference ``SCALE_REF`` and its 4 sources, upscaled to ``width x height``,
    as a COLMAP project in ``target`` (the other images deregistered). Returns the
    reference's image id."""
    import cv2
    import pycolmap

    from aacvp_cli.scene.colmap import load_scene
    from aacvp_cli.scene.views import select_sources

    scene = load_scene(TEMPLE)
    selection = select_sources(scene, 4, [SCALE_REF])[0]
    keep = {scene.views[i].image_id for i in [SCALE_REF, *selection.sources]}
    rec = pycolmap.Reconstruction(str(TEMPLE / "sparse" / "0"))
    for image_id in [i for i in rec.images if i not in keep]:
        rec.deregister_frame(rec.images[image_id].frame_id)
    for camera in rec.cameras.values():
        camera.rescale(width, height)
    for folder in ("sparse/0", "images"):
        (target / folder).mkdir(parents=True)
    rec.write(str(target / "sparse" / "0"))
    for image_id in keep:
        name = rec.images[image_id].name
        image = cv2.imread(str(TEMPLE / "images" / name), cv2.IMREAD_COLOR)
        resized = cv2.resize(image, (width, height), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(target / "images" / name), resized)
    return scene.views[SCALE_REF].image_id


def case_scale(size: str, weights: Path | None) -> dict:
    from aacvp_cli.scene.colmap import load_scene

    width, height = (int(v) for v in size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        project = Path(tmp) / "project"
        ref_id = scaled_project(project, width, height)  # before load_scene reads it
        ref = load_scene(project).view_index(ref_id)
        _, run, _ = _depth_run(project, Path(tmp) / "out", [ref], "auto", weights)
    entry = next(iter(run["references"].values()))
    return {"size": size, "seconds": entry["seconds"], "peak_mb": rss_mb(),
            "network": sum(lv["seconds"] for lv in entry["levels"]),
            "tiles": [lv["tiles"] for lv in entry["levels"]],
            "levels": run["config"]["levels"], "mpix": width * height / 1e6}


def case_synthetic(precision: str, weights: Path | None) -> dict:
    from aacvp_cli.evaluation.depth import evaluate_depth

    with tempfile.TemporaryDirectory() as tmp:
        summary, run, _ = _depth_run(SYNTHETIC, Path(tmp), None, precision, weights)
        report = evaluate_depth(Path(tmp), SYNTHETIC / "gt_depth").overall.summary()
    return {"precision": summary.precision, "abs_rel": report["abs_rel"],
            "within_1pct": report["within_1pct"], "completeness": report["completeness"],
            "views": len(summary.done)}


def run_case(name: str, args) -> dict:
    cmd = [sys.executable, __file__, "--case", name, "--threads", str(args.threads),
           "--views", str(args.views)]
    if args.weights is not None:
        cmd += ["--weights", str(args.weights)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"case {name} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def dispatch(name: str, args) -> dict:
    kind, *rest = name.split(":")
    if kind == "conv":
        return case_conv()
    if kind == "temple":
        return case_temple(rest[0], args.views, args.weights)
    return {"scale": case_scale, "synthetic": case_synthetic}[kind](rest[0], args.weights)


def report(args) -> str:
    """Run every case and return the markdown report (rows are printed as they come)."""
    load = " / ".join(f"{v:.1f}" for v in os.getloadavg())
    lines = [f"# Depth-stage benchmark ({date.today()})", "",
             f"Machine: {cpu_name()}, {args.threads} threads, torch {torch.__version__}; "
             f"load average before the run {load} (shared machine: other jobs ran).",
             f"Weights: {args.weights or 'the shipped checkpoint'}.", ""]
    conv = run_case("conv", args)
    lines += ["## Convolution throughput (the yardstick)", "", "| convolution | GFLOP/s |",
              "|---|---|"] + [f"| {k} | {v:.0f} |" for k, v in conv.items()]
    peak = max(v for k, v in conv.items() if "bf16" in k)
    lines += _temple_rows(args, peak) + _scale_rows(args)
    if not args.quick:
        lines += _synthetic_rows(args)
    return "\n".join(lines) + "\n"


def _temple_rows(args, peak: float) -> list[str]:
    lines = ["", f"## temple_ring 640x480, 4 sources, first {args.views} references", "",
             "| precision | levels | s/view warm | network s/view | GFLOP/view | GFLOP/s | "
             "of the best conv | peak RSS MB | sparse within 1 % | coverage |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for precision in ("bf16",) if args.quick else ("bf16", "fp32"):
        r = run_case(f"temple:{precision}", args)
        rate = r["gflop"] / r["warm"]
        lines.append(f"| {r['precision']} | {r['levels']} | {r['warm']:.2f} | "
                     f"{r['network']:.2f} | {r['gflop']:.0f} | {rate:.0f} | "
                     f"{rate / peak:.0%} | {r['peak_mb']:.0f} | {r['within_1pct']:.4f} | "
                     f"{r['coverage']:.3f} |")
        print(lines[-1], flush=True)
    return lines


def _scale_rows(args) -> list[str]:
    lines = ["", "## One reference + 4 sources at growing size (default preset and budget, "
             "cold features: 5 images)", "",
             "| size | levels | tiles per level (coarse first) | seconds | network s | "
             "s per Mpix | peak RSS MB |", "|---|---|---|---|---|---|---|"]
    for size in SCALES[:1] if args.quick else SCALES:
        r = run_case(f"scale:{size}", args)
        lines.append(f"| {size} | {r['levels']} | {r['tiles']} | {r['seconds']:.2f} | "
                     f"{r['network']:.2f} | {r['seconds'] / r['mpix']:.2f} | "
                     f"{r['peak_mb']:.0f} |")
        print(lines[-1], flush=True)
    return lines


def _synthetic_rows(args) -> list[str]:
    lines = ["", "## sample_data/synthetic_room (12 views 640x480, exact depth)", "",
             "| precision | AbsRel | within 1 % | completeness |", "|---|---|---|---|"]
    for precision in ("bf16", "fp32"):
        r = run_case(f"synthetic:{precision}", args)
        lines.append(f"| {r['precision']} | {r['abs_rel']:.4f} | {r['within_1pct']:.4f} | "
                     f"{r['completeness']:.3f} |")
        print(lines[-1], flush=True)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--views", type=int, default=10, help="temple references timed")
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--quick", action="store_true",
                        help="bf16 only, 3 temple references, the 640x480 scaling case only")
    parser.add_argument("--case", help="internal: run one case and print its JSON")
    parser.add_argument("--out", type=Path, help="also write the markdown report here")
    args = parser.parse_args()
    if args.quick:
        args.views = min(args.views, 3)
    torch.set_num_threads(args.threads)
    if args.case:
        print(json.dumps(dispatch(args.case, args)))
        return
    text = report(args)
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
