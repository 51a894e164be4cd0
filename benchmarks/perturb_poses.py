"""Copies of held-out synthetic projects whose camera poses are slightly wrong, as SfM or SLAM
poses are: every image's rotation turned by a small random rotation that moves the image centre
by ``--pixels`` pixels (root mean square over images; the images, depths and sparse points are
the exact scene's). Used to measure how depth maps degrade with pose error::

    python benchmarks/perturb_poses.py work_out/s20q/synth work_out/pose1/synth --pixels 1
    python benchmarks/eval_weights.py W.pt --synth-scenes 2 --projects --work work_out/pose1

Each scene folder of SRC (``scene_*`` with ``synth.json``) is mirrored in DST: ``images`` and
``gt_depth`` as symbolic links, ``sparse/0`` rewritten by pycolmap with the perturbed poses.
The reference's ground truth is left as it is: a rotation of 1 px at f = 650 (0.09 degree)
changes a pixel's z-depth by under 0.1 %, a tenth of the 1 % threshold.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.geometry.camera import random_turn, turn_camera  # noqa: E402


def perturb_scene(src: Path, dst: Path, pixels: float, rng: np.random.Generator) -> float:
    """Write ``dst`` as ``src`` with perturbed poses; returns the RMS centre shift in pixels."""
    import pycolmap

    dst.mkdir(parents=True, exist_ok=True)
    for name in ("images", "gt_depth"):
        link = dst / name
        if not link.exists():
            link.symlink_to((src / name).resolve(), target_is_directory=True)
    shutil.copy2(src / "synth.json", dst / "synth.json")
    rec = pycolmap.Reconstruction(str(src / "sparse" / "0"))
    shifts = []
    for image in rec.images.values():
        focal = float(np.mean(rec.cameras[image.camera_id].calibration_matrix()[[0, 1], [0, 1]]))
        turn = random_turn(pixels, focal, rng)
        shifts.append(focal * np.hypot(turn[0], turn[1]))
        frame = rec.frames[image.frame_id]  # trivial rigs: the frame's pose is the camera's
        pose = turn_camera(frame.rig_from_world.matrix(), turn)
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:, :3]), pose[:, 3])
    rec.update_point_3d_errors()  # so that the model's errors are those of the new poses
    out = dst / "sparse" / "0"
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
    return float(np.sqrt(np.mean(np.square(shifts))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="folder of synthetic scenes (aacvp synth)")
    parser.add_argument("dst", type=Path, help="where the perturbed copies go")
    parser.add_argument("--pixels", type=float, default=1.0,
                        help="RMS image-centre shift of the pose error, in pixels")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    scenes = sorted(p for p in args.src.glob("scene_*") if (p / "synth.json").exists())
    if not scenes:
        raise SystemExit(f"no synthetic scene (scene_*/synth.json) in {args.src}")
    for scene in scenes:
        rms = perturb_scene(scene, args.dst / scene.name, args.pixels, rng)
        print(f"{scene.name}: poses turned, RMS centre shift {rms:.2f} px")


if __name__ == "__main__":
    main()
