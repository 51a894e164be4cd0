"""Benchmark the AACVP-MVSNet forward pass on the CPU: seconds, peak memory, GFLOP, GFLOP/s.

Run: ``python benchmarks/bench_network.py [--threads 2] [--full] [--compare REV]
[--out FILE]``. Every case runs in its own subprocess, so its peak memory is that process's max RSS
(``resource.getrusage``; torch allocations are invisible to tracemalloc); ``base`` is the RSS
before the measured call (torch, model, inputs), ``peak - base`` what the call added.
GFLOP: the convolutions and matrix products, counted by ``torch.utils.flop_counter`` on the
meta device (warping, attention and softmax arithmetic are not counted, their time is).

The table: one view (1 reference + 4 sources) at 640x480 (levels 2, coarsest 160x120) and
1600x1200 (levels 4, coarsest 100x75), float32 and bfloat16 (``prepare_for_inference``), each
with the CPU kernels and with the tensor code: seconds cold and warm, GFLOP/s, the time
split and peak RSS. ``--full`` adds the components with and without each speed-up, the
feature pyramid of one 1600x1200 image with and without row chunks, and a training step at
the paper's 160x128 with the group-wise correlation volume against the variance volume;
``--compare REV`` the depth stage of this checkout against commit REV on temple_ring.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import resource
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import torch
from machine import cpu_flags, cpu_name

from aacvp_cli.config import FEATURE_LAYOUTS, NetworkConfig
from aacvp_cli.network.fast_inference import prepare_for_inference
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.network.pyramid import normalize_images
from aacvp_cli.network.regularization import fold_batchnorm

SIZES = {"640x480": (480, 640, 2), "1600x1200": (1200, 1600, 4)}


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def scene(h: int, w: int, views: int = 5, batch: int = 1, device: str = "cpu"):
    """Random images, shared K, sources on a small arc: forward's arguments."""
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(batch, views, 3, h, w, generator=gen)
    K = torch.tensor([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1.0]])
    poses = torch.eye(4).repeat(batch, views, 1, 1)
    for s in range(1, views):
        poses[:, s, 0, 3] = 0.1 * (-1) ** s * (1 + s // 2)
        poses[:, s, 1, 3] = 0.03 * s
    args = (images, K.expand(batch, views, 3, 3).clone(), poses,
            torch.full((batch,), 2.0), torch.full((batch,), 6.0))
    return tuple(a.to(device) for a in args)


def forward_gflop(h: int, w: int, levels: int, config: NetworkConfig | None = None) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    model = AACVPMVSNet(config).eval().to("meta")
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(*scene(h, w, device="meta"), levels=levels)
    return counter.get_total_flops() / 1e9


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def best_of(fn, repeats: int) -> tuple[float, float]:
    """(wall seconds, CPU seconds of all threads) of the fastest of ``repeats`` calls."""
    best = (float("inf"), float("inf"))
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), cpu_seconds()
        fn()
        best = min(best, (time.perf_counter() - wall, cpu_seconds() - cpu))
    return best


def case_view(size: str, precision: str, features: str = "paper") -> dict:
    """Cold and warm seconds of one view (1 reference + 4 sources), with the time split.

    Cold: the whole forward, features of all 5 images inside; warm: the same with the
    features already computed (as in a project run, where each image's features are cached).
    ``features``: the extractor's layout (``config.FEATURE_LAYOUTS``).
    Split of the cold run: features, warping + correlation (the cost volumes), 3D U-Net,
    hypotheses + upsampling, the rest (softmax, depth regression, confidence, glue).
    """
    import aacvp_cli.network.model as model_module

    h, w, levels = SIZES[size]
    torch.manual_seed(0)
    config = NetworkConfig(feature_layout=features)
    model = prepare_for_inference(AACVPMVSNet(config).eval(), "cpu", precision)
    args = scene(h, w)
    split: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **k):
            start = time.perf_counter()
            out = fn(*a, **k)
            split[name] = split.get(name, 0.0) + time.perf_counter() - start
            return out
        return wrapper

    model.pyramid_features = timed("features", model.pyramid_features)
    model_module.build_cost_volume = timed("cost volume", model_module.build_cost_volume)
    for name in ("sweep_planes", "upsample_depth", "epipolar_depth_step", "residual_planes"):
        setattr(model_module, name, timed("hypotheses", getattr(model_module, name)))
    for regularizer in (model.regularizer, getattr(model, "residual_regularizer", None)):
        if regularizer is not None:
            regularizer.forward = timed("3D U-Net", regularizer.forward)
    base = rss_mb()  # max RSS is a high-water mark: read it before the warm-up
    with torch.inference_mode():
        model(*args, levels=levels)  # warm-up (oneDNN kernels for these shapes)
        repeats = 2 if size == "640x480" else 1
        best_split, cold = {}, float("inf")
        for _ in range(repeats):
            split.clear()
            start = time.perf_counter()
            model(*args, levels=levels)
            seconds = time.perf_counter() - start
            if seconds < cold:
                cold, best_split = seconds, dict(split)
        features = model.pyramid_features(args[0].flatten(0, 1), levels)
        model.pyramid_features = lambda images, lv: features  # cached, as in a project
        warm = min(best_of(lambda: model(*args, levels=levels), repeats)[0], cold)
    best_split["rest"] = cold - sum(best_split.values())
    return {"cold": cold, "warm": warm, "split": best_split, "base_mb": base,
            "peak_mb": rss_mb(), "gflop": forward_gflop(h, w, levels, config),
            "kernels": os.environ.get("AACVP_CPU_KERNELS", "1") != "0"}


def case_calibration() -> dict:
    """GFLOP/s of one Conv3d 16 -> 16 on 8x240x320, as quoted in issue 3 for an idle machine."""
    conv = torch.nn.Conv3d(16, 16, 3, padding=1, bias=False).eval()
    x = torch.randn(1, 16, 8, 240, 320)
    flop = 2 * 16 * 16 * 27 * x[0, 0].numel()
    conv_cl = copy.deepcopy(conv).to(memory_format=torch.channels_last_3d)
    x_cl = x.contiguous(memory_format=torch.channels_last_3d)

    def bf16():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            conv_cl(x_cl)

    results = {}
    with torch.inference_mode():
        for name, fn in [("fp32 NCDHW", lambda: conv(x)), ("fp32 channels-last",
                         lambda: conv_cl(x_cl)), ("bf16 channels-last", bf16)]:
            fn()
            results[name] = flop / best_of(fn, 3)[0] / 1e9
    return results


def case_components() -> dict:
    """Feature extractor on one 640x480 image and the 3D U-Net on its finest volume."""
    torch.manual_seed(0)
    base = AACVPMVSNet().eval()
    folded = AACVPMVSNet().eval()
    folded.load_state_dict(base.state_dict())
    fold_batchnorm(folded.regularizer)
    variants = {"eval model (unfolded, NCHW, fp32)": base, "BN folded only": folded}
    for precision in ("fp32", "bf16"):
        for cl in (False, True):
            name = f"{precision}, {'channels-last' if cl else 'NCHW'}, fast layers"
            variants[name] = prepare_for_inference(base, "cpu", precision, channels_last=cl)
    no_fuse = prepare_for_inference(base, "cpu", "fp32", channels_last=True)
    for module in no_fuse.modules():  # undo the oneDNN 3D swap, keep the fast attention
        if type(module).__name__.startswith(("Fused", "OneDnn")):
            module.__class__ = type(module).__mro__[1]
    variants["fp32, channels-last, attention only (no oneDNN 3D)"] = no_fuse
    image = normalize_images(torch.rand(1, 3, 480, 640))
    volume = torch.randn(1, 4, 8, 480, 640) * 0.1
    results = {}
    with torch.inference_mode():
        for name, model in variants.items():
            cl = getattr(model, "channels_last", False)
            vol = volume.contiguous(memory_format=torch.channels_last_3d) if cl else volume
            with model._autocast(image.device):
                feats = best_of(lambda m=model: m.pyramid_features(image, 0), 2)
                unet = best_of(lambda m=model, v=vol: m.regularizer(v), 2)
                att_in = torch.randn(1, 16, 480, 640)
                att = best_of(lambda m=model, x=att_in: m.features.attention(x), 2)
            results[name] = {"features": feats, "attention": att, "unet": unet}
    return results


def case_features(chunked: bool) -> dict:
    h, w = SIZES["1600x1200"][:2]
    torch.manual_seed(0)
    model = prepare_for_inference(AACVPMVSNet(), "cpu", "fp32")
    if not chunked:
        model.feature_chunk_pixels = None
    image = torch.rand(1, 3, h, w)
    with torch.inference_mode():
        base = rss_mb()
        seconds, cpu = best_of(lambda: model.pyramid_features(image, 4), 1)
    return {"seconds": seconds, "cpu": cpu, "base_mb": base, "peak_mb": rss_mb()}


def case_train(mode: str, batch: int = 4) -> dict:
    """One training step (forward + backward) at 160x128, 3 views, 2 levels (the paper's)."""
    torch.manual_seed(0)
    model = AACVPMVSNet(NetworkConfig(cost_mode=mode)).train()
    args = scene(128, 160, views=3, batch=batch)
    volumes = []
    saved = {}

    def pack(tensor):  # bytes of every distinct storage autograd keeps for the backward
        storage = tensor.untyped_storage()
        saved[storage.data_ptr()] = storage.nbytes()
        return tensor

    model.regularizer.register_forward_pre_hook(
        lambda _, inputs: volumes.append(inputs[0].numel() * inputs[0].element_size()))
    base = rss_mb()
    start = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = model(*args, levels=2)
    sum(d.mean() for d in out["depths"]).backward()
    return {"seconds": time.perf_counter() - start, "base_mb": base, "peak_mb": rss_mb(),
            "volume_mb": sum(volumes) / 2**20, "saved_mb": sum(saved.values()) / 2**20,
            "batch": batch}


def run_case(name: str, threads: int, env: dict | None = None) -> dict:
    cmd = [sys.executable, __file__, "--case", name, "--threads", str(threads)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True,
                          env={**os.environ, **(env or {})})
    return json.loads(done.stdout.strip().splitlines()[-1])


def dispatch(name: str) -> dict:
    kind, *rest = name.split(":")
    if kind == "view":
        return case_view(*rest)
    if kind == "calibration":
        return case_calibration()
    if kind == "components":
        return case_components()
    if kind == "features":
        return case_features(rest[0] == "chunked")
    return case_train(rest[0])


PARTS = ("features", "cost volume", "3D U-Net", "hypotheses", "rest")


def view_table(threads: int, layouts: tuple[str, ...] = ("paper",)) -> list[str]:
    """The per-view table: each size and precision, with the CPU kernels and without, and
    each feature extractor layout of ``layouts`` (with the kernels)."""
    lines = ["## Per view, 1 reference + 4 sources (random weights)", "",
             "Cold: features of all 5 images in the timed region; warm: features cached. "
             "Split of the cold run in seconds: features / warping + correlation / 3D U-Net / "
             "hypotheses + upsampling / the rest. GFLOP/s of the cold run (convolutions and "
             "matrix products only). `kernels`: the CPU kernels of `network/cpu_kernels.py`; "
             "`tensor code`: `AACVP_CPU_KERNELS=0`; `light`: the light feature extractor "
             "(`--features light`).", "",
             "| size | precision | code | cold s | warm s | GFLOP | GFLOP/s | split (s) | "
             "peak RSS MB |", "|---|---|---|---|---|---|---|---|---|"]
    runs = [("paper", "1"), ("paper", "0")] if "paper" in layouts else []
    runs += [(layout, "1") for layout in layouts if layout != "paper"]
    for size in SIZES:
        for precision in ("fp32", "bf16"):
            for layout, kernels in runs:
                r = run_case(f"view:{size}:{precision}:{layout}", threads,
                             {"AACVP_CPU_KERNELS": kernels})
                code = "kernels" if r["kernels"] else "tensor code"
                code += f", {layout}" if layout != "paper" else ""
                split = " / ".join(f"{r['split'].get(p, 0.0):.2f}" for p in PARTS)
                lines.append(f"| {size} | {precision} | {code} | {r['cold']:.2f} | "
                             f"{r['warm']:.2f} | {r['gflop']:.0f} | "
                             f"{r['gflop'] / r['cold']:.0f} | {split} | {r['peak_mb']:.0f} |")
                print(lines[-1], flush=True)
    return lines


def report(threads: int, full: bool = False, layouts: tuple[str, ...] = ("paper",)) -> str:
    cpu = cpu_name(fallback="unknown CPU")
    lines = [f"# Network benchmark ({date.today()})", "",
             f"Machine: {platform.machine()}, {cpu} ({cpu_flags()}), {threads} threads, "
             f"torch {torch.__version__}; load average {os.getloadavg()[0]:.1f} at the start "
             f"on {os.cpu_count()} cores. Wall times are the best of 1-2 runs.", "",
             "Random weights (timing and memory do not depend on them); `reference` is the "
             "eval-mode model as training builds it; fp32 / bf16 are `prepare_for_inference`.",
             ""]
    cal = run_case("calibration", threads)
    lines += ["Load check, Conv3d 16 -> 16 on 8x240x320 (issue 3, idle machine: 113 / 219 / 425 "
              "GFLOP/s): " + ", ".join(f"{k} {v:.0f}" for k, v in cal.items()) + " GFLOP/s.", ""]
    lines += view_table(threads, layouts)
    if not full:
        return "\n".join(lines) + "\n"
    lines += ["", "## Components at 640x480: wall s / CPU s (best of 2)", "",
              "| variant | features (1 image) | attention alone | 3D U-Net (4x8x480x640) |",
              "|---|---|---|---|"]
    for name, r in run_case("components", threads).items():
        cells = " | ".join(f"{r[k][0]:.2f} / {r[k][1]:.2f}" for k in ("features", "attention",
                                                                     "unet"))
        lines.append(f"| {name} | {cells} |")
    lines += ["", "## Feature pyramid of one 1600x1200 image (levels 4, fp32)", "",
              "| extraction | seconds | CPU s | peak RSS MB | added MB |", "|---|---|---|---|---|"]
    for mode in ("unchunked", "chunked"):
        r = run_case(f"features:{mode}", threads)
        lines.append(f"| {mode} | {r['seconds']:.2f} | {r['cpu']:.1f} | {r['peak_mb']:.0f} | "
                     f"{r['peak_mb'] - r['base_mb']:.0f} |")
    lines += ["", "## Training step at 160x128, 3 views, 2 levels (paper Table: about -10 %)", "",
              "| cost volume | batch | volumes MB | saved for backward MB | peak RSS MB | "
              "added MB | seconds |", "|---|---|---|---|---|---|---|"]
    rows = {mode: run_case(f"train:{mode}", threads) for mode in ("variance", "gwc")}
    for mode, r in rows.items():
        lines.append(f"| {mode} | {r['batch']} | {r['volume_mb']:.1f} | {r['saved_mb']:.1f} | "
                     f"{r['peak_mb']:.0f} | {r['peak_mb'] - r['base_mb']:.0f} | "
                     f"{r['seconds']:.2f} |")
    var, gwc = rows["variance"], rows["gwc"]
    lines += ["", f"GWC against variance: volumes {gwc['volume_mb'] / var['volume_mb'] - 1:+.0%}, "
              f"saved for backward {gwc['saved_mb'] / var['saved_mb'] - 1:+.1%}, added RSS "
              f"{(gwc['peak_mb'] - gwc['base_mb']) / (var['peak_mb'] - var['base_mb']) - 1:+.1%}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--case", help="internal: run one case and print its JSON")
    parser.add_argument("--out", type=Path, help="also write the markdown report here")
    parser.add_argument("--full", action="store_true",
                        help="also the component, feature-chunk and training-step sections")
    parser.add_argument("--features", nargs="+", default=["paper"], choices=FEATURE_LAYOUTS,
                        help="feature extractor layouts to time (paper: also without the "
                             "CPU kernels)")
    parser.add_argument("--compare", metavar="REV",
                        help="also time the depth stage against commit REV (bench_compare.py)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.case:
        print(json.dumps(dispatch(args.case)))
        return
    text = report(args.threads, args.full, tuple(args.features))
    if args.compare:
        text += "\n## Against " + args.compare + " (bench_compare.py)\n"
        for precision in ("fp32", "bf16"):
            done = subprocess.run([sys.executable, str(Path(__file__).with_name(
                "bench_compare.py")), args.compare, "--threads", str(args.threads), "--refs",
                "4", "--precision", precision], capture_output=True, text=True, check=True)
            text += "\n" + done.stdout
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
