"""Copies of held-out synthetic projects whose camera poses are slightly wrong, as SfM or SLAM
poses are: every image's rotation turned by a small random rotation that moves the image centre
by ``--pixels`` pixels (root mean square over images; the images, depths and sparse points are
the exact scene's). Used to measure how depth maps degrade with pose error::

    python benchmarks/perturb_poses.py work_out/s20q/synth work_out/pose1/synth --pixels 1
    python benchmarks/eval_weights.py W.pt --synth-scenes 2 --projects --work work_out/pose1

``--views K`` turns only a block of K consecutive images per scene (a block registered
badly together, as in the temple ring), the others keep their exact poses. SRC may also be one
project (``SRC/sparse/0``, e.g. a training project): DST is then its perturbed copy.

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


def perturb_scene(src: Path, dst: Path, pixels: float, rng: np.random.Generator,
                  views: int | None = None, focal_error: float = 0.0) -> float:
    """Write ``dst`` as ``src`` with perturbed poses (``views``: only a block of that many
    consecutive images, the others exact; ``focal_error``: also scale those images' focal
    lengths by ``1 + focal_error / 100`` in the model, a calibration error no pose explains);
    returns the RMS centre shift of the turned images in pixels."""
    import pycolmap

    dst.mkdir(parents=True, exist_ok=True)
    for name in ("images", "gt_depth"):
        link = dst / name
        if (src / name).is_dir() and not link.exists():
            link.symlink_to((src / name).resolve(), target_is_directory=True)
    if (src / "synth.json").is_file():
        shutil.copy2(src / "synth.json", dst / "synth.json")
    rec = pycolmap.Reconstruction(str(src / "sparse" / "0"))
    shifts = []
    ids = sorted(rec.images)
    if views is not None and views < len(ids):
        start = int(rng.integers(0, len(ids) - views + 1))
        ids = ids[start:start + views]
    for image in (rec.images[i] for i in ids):
        focal = float(np.mean(rec.cameras[image.camera_id].calibration_matrix()[[0, 1], [0, 1]]))
        turn = random_turn(pixels, focal, rng)
        shifts.append(focal * np.hypot(turn[0], turn[1]))
        frame = rec.frames[image.frame_id]  # trivial rigs: the frame's pose is the camera's
        pose = turn_camera(frame.rig_from_world.matrix(), turn)
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:, :3]), pose[:, 3])
        if focal_error:
            camera = rec.cameras[image.camera_id]
            if sum(i.camera_id == image.camera_id for i in rec.images.values()) > 1:
                raise SystemExit(f"--focal needs a camera per image; {image.name} shares one")
            params = np.array(camera.params)
            params[camera.focal_length_idxs()] *= 1 + focal_error / 100
            camera.params = params
    rec.update_point_3d_errors()  # so that the model's errors are those of the new poses
    out = dst / "sparse" / "0"
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
    return float(np.sqrt(np.mean(np.square(shifts))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path,
                        help="folder of synthetic scenes (aacvp synth), or one project")
    parser.add_argument("dst", type=Path, help="where the perturbed copies go")
    parser.add_argument("--pixels", type=float, default=1.0,
                        help="RMS image-centre shift of the pose error, in pixels")
    parser.add_argument("--views", type=int, default=None,
                        help="turn only a block of this many consecutive images per scene "
                        "(the others keep their exact poses; default: every image)")
    parser.add_argument("--focal", type=float, default=0.0,
                        help="also make the perturbed images' focal lengths this many per "
                        "cent too long in the model (their images stay as they are)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    if (args.src / "sparse" / "0").is_dir():  # one project (real images: no ground truth)
        scenes, targets = [args.src], [args.dst]
    else:
        scenes = sorted(p for p in args.src.glob("scene_*") if (p / "synth.json").exists())
        targets = [args.dst / scene.name for scene in scenes]
    if not scenes:
        raise SystemExit(f"no project (sparse/0) and no synthetic scene (scene_*/synth.json) "
                         f"in {args.src}")
    for scene, target in zip(scenes, targets, strict=True):
        rms = perturb_scene(scene, target, args.pixels, rng, args.views, args.focal)
        which = "poses" if args.views is None else f"{args.views} poses"
        print(f"{scene.name}: {which} turned, RMS centre shift {rms:.2f} px")


if __name__ == "__main__":
    main()
