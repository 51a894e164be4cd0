"""Would a second, half-size depth run help where the network is unsure? Merge by confidence.

For each reference with maps in both runs (``aacvp reconstruct P --run FULL --no-fuse`` and
the same with ``--max-size`` half the images' longest side into HALF), the half-size depth
and confidence are upsampled (nearest) to the full grid and each pixel takes the map whose
confidence is higher; the merged maps go to ``MERGED`` (with FULL's ``views.json`` and
``run.json``, so the sparse check reads them on FULL's grid). Prints the sparse check
(share of the project's sparse points within 1 % / 2 % / 5 %) of FULL, HALF and the merge, and
the share of pixels the merge took from HALF.

    python benchmarks/scale_merge.py PROJECT FULL HALF MERGED [PROJECT FULL HALF MERGED ...]
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.evaluation.sparse import check_scene  # noqa: E402
from aacvp_cli.io.layout import OutputLayout  # noqa: E402
from aacvp_cli.io.pfm import read_pfm, write_pfm  # noqa: E402
from aacvp_cli.scene.colmap import load_scene  # noqa: E402


def merge_runs(full: Path, half: Path, merged: Path) -> float:
    """Write the confidence merge of ``full`` and ``half`` into ``merged``; returns the share
    of pixels taken from ``half``."""
    a, b, out = OutputLayout(full), OutputLayout(half), OutputLayout(merged)
    merged.mkdir(parents=True, exist_ok=True)
    for record in (a.views_json, a.run_json):
        shutil.copy(record, merged / record.name)
    taken = pixels = 0
    for path in sorted(a.depth_dir.rglob("*.pfm")):
        name = str(path.relative_to(a.depth_dir))[: -len(".pfm")]
        if not b.depth(name).is_file():
            continue
        depth, conf = read_pfm(a.depth(name)), read_pfm(a.confidence(name))
        size = (depth.shape[1], depth.shape[0])
        up_depth = cv2.resize(read_pfm(b.depth(name)), size, interpolation=cv2.INTER_NEAREST)
        up_conf = cv2.resize(read_pfm(b.confidence(name)), size, interpolation=cv2.INTER_NEAREST)
        use_half = up_conf > conf
        write_pfm(out.depth(name), np.where(use_half, up_depth, depth).astype(np.float32))
        write_pfm(out.confidence(name), np.maximum(conf, up_conf).astype(np.float32))
        taken += int(use_half.sum())
        pixels += use_half.size
    return taken / max(pixels, 1)


def shares(project: Path, run: Path) -> tuple[list[float], int]:
    scene = load_scene(project, out_dir=run, check_images=False)
    report = check_scene(scene, run, skip_missing=True)
    return report.overall.shares(), report.overall.observations


def main(argv: list[str]) -> None:
    if not argv or len(argv) % 4:
        raise SystemExit(__doc__)
    print("| project | maps | within 1 % | within 2 % | within 5 % | observations |")
    print("|---|---|---|---|---|---|")
    for i in range(0, len(argv), 4):
        project, full, half, merged = (Path(p) for p in argv[i:i + 4])
        from_half = merge_runs(full, half, merged)
        for label, run in (("full", full), ("half", half),
                           (f"merge ({from_half:.0%} of pixels from half)", merged)):
            values, observations = shares(project, run)
            print(f"| {project.name} | {label} | " + " | ".join(f"{v:.3f}" for v in values[:3])
                  + f" | {observations:,} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
