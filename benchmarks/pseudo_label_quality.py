"""How good are a run's pseudo-labels? Raw depth maps against fused, filtered ones.

For each project run (``aacvp reconstruct P --run RUN --no-fuse`` then ``aacvp fuse P --run RUN
--filtered-depth``), per kind of map (``depth/``: every pixel, ``filtered/``: the pixels fusion's
geometric check kept): the share of pixels with a label, the share of the project's sparse
points (all of them, any track) that land on a labelled pixel, and of those the share within
1 % and 5 % of the point's depth. Prints a markdown table.

    python benchmarks/pseudo_label_quality.py ../shared/data/train/sceaux work_out/pseudo/sceaux \
        [PROJECT RUN ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aacvp_cli.evaluation.maps import read_depth  # noqa: E402
from aacvp_cli.evaluation.sparse import check_scene  # noqa: E402
from aacvp_cli.io.layout import OutputLayout  # noqa: E402
from aacvp_cli.scene.colmap import load_scene  # noqa: E402


def label_quality(project: Path, run: Path) -> dict[str, dict[str, float]]:
    """Per map kind (``depth``, ``filtered``): labelled pixel share, point coverage, within
    1 % and 5 % (shares of the points that land on a label), by ``evaluation.sparse``'s
    check of the maps of that kind."""
    scene = load_scene(project, out_dir=run, check_images=False)
    layout = OutputLayout(run)
    out = {}
    for kind, path_of in (("depth", layout.depth), ("filtered", layout.filtered_depth)):
        maps = {v.name: path_of(v.name) for v in scene.views if path_of(v.name).is_file()}
        report = check_scene(scene, run, maps=maps, skip_missing=True)
        pixels = labelled = 0
        for path in maps.values():
            depth = read_depth(path)
            pixels += depth.size
            labelled += int((depth > 0).sum())
        rel = [item.rel for item in report.images]
        rel = np.concatenate(rel) if rel else np.zeros(0)
        points = sum(item.observations for item in report.images)
        out[kind] = {"labelled": labelled / max(pixels, 1), "coverage": rel.size / max(points, 1),
                     "within_1": float((rel < 0.01).mean()) if rel.size else float("nan"),
                     "within_5": float((rel < 0.05).mean()) if rel.size else float("nan")}
    return out


def main(argv: list[str]) -> None:
    if len(argv) < 2 or len(argv) % 2:
        raise SystemExit(__doc__)
    print("| project | maps | pixels labelled | points on a label | within 1 % | within 5 % |")
    print("|---|---|---|---|---|---|")
    for project, run in zip(argv[::2], argv[1::2], strict=True):
        for kind, row in label_quality(Path(project), Path(run)).items():
            print(f"| {Path(project).name} | {kind}/ | {row['labelled']:.3f} | "
                  f"{row['coverage']:.3f} | {row['within_1']:.3f} | {row['within_5']:.3f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
