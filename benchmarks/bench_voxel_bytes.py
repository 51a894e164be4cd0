"""Peak bytes per cost-volume voxel of one level (what ``inference/tiling.BYTES_PER_VOXEL``
budgets), measured; prints a table.

Each case runs in a fresh subprocess: a network prepared for inference
(``prepare_for_inference``, random weights), reference features and 4 sources' features of one
level already in memory, then one ``estimate_level`` call (cost volume, 3D U-Net, softmax,
regression) on H x W pixels x D planes; the call's peak RSS above the RSS before it
(``resource.getrusage``), divided by H * W * D.

    python benchmarks/bench_voxel_bytes.py [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys

import torch

CASES = [(480, 640, 8), (240, 320, 48), (600, 800, 8)]


def run_case(height: int, width: int, planes: int, precision: str, weights: bool) -> dict:
    from aacvp_cli.config import NetworkConfig
    from aacvp_cli.network.fast_inference import prepare_for_inference
    from aacvp_cli.network.model import AACVPMVSNet, LevelInputs

    torch.manual_seed(0)
    model = AACVPMVSNet(NetworkConfig(source_weights=weights)).eval()
    model = prepare_for_inference(model, "cpu", precision)
    feats = [torch.randn(1, 16, height, width).contiguous(memory_format=torch.channels_last)
             for _ in range(5)]
    K = torch.tensor([[width * 0.8, 0, width / 2], [0, width * 0.8, height / 2], [0, 0, 1.0]])[None]
    poses = []
    for s in range(4):
        pose = torch.eye(4)[None].clone()
        pose[0, 0, 3] = 0.1 * (-1) ** s
        poses.append(pose)
    depth = torch.linspace(2.0, 6.0, planes).view(1, planes, 1, 1).expand(1, planes, height, width)
    inputs = LevelInputs(feats[0], feats[1:], K, [K] * 4, poses)
    with torch.inference_mode():
        model.estimate_level(LevelInputs(feats[0][..., :32, :32], feats[1:], K, [K] * 4, poses),
                             depth[..., :32, :32].contiguous())  # warm: kernels, allocator
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        model.estimate_level(inputs, depth.contiguous())
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"bytes_per_voxel": (peak - before) / (height * width * planes)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--case", help="internal: one case as JSON")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.case:
        print(json.dumps(run_case(**json.loads(args.case))))
        return
    from aacvp_cli.inference.tiling import BYTES_PER_VOXEL
    from aacvp_cli.network.fast_inference import bf16_native

    precisions = ["fp32"] + (["bf16"] if bf16_native("cpu") else [])
    print(f"budgeted: BYTES_PER_VOXEL = {BYTES_PER_VOXEL}; 4 sources, {args.threads} threads")
    print("| H x W x D | precision | source weights | bytes per voxel |")
    print("|---|---|---|---:|")
    for h, w, d in CASES:
        for precision in precisions:
            for weights in (False, True):
                case = json.dumps(dict(height=h, width=w, planes=d, precision=precision,
                                       weights=weights))
                out = subprocess.run([sys.executable, __file__, "--threads", str(args.threads),
                                      "--case", case], capture_output=True, text=True, check=True)
                value = json.loads(out.stdout.strip().splitlines()[-1])["bytes_per_voxel"]
                print(f"| {h} x {w} x {d} | {precision} | {'yes' if weights else 'no'} | "
                      f"{value:.0f} |", flush=True)


if __name__ == "__main__":
    main()
