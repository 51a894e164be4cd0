"""How well the confidence maps rank pixels by depth error (sparsification AUC), per run.

For each (RUN, PROJECT) pair: the run's ``depth/`` and ``confidence/`` maps against the
project's ``gt_depth/`` (same grid: synthetic projects are processed at full size), pooled
over every image. Errors: relative depth error (AbsRel per pixel) and "outside 1 %" (0/1).
``gain`` is the share of the oracle's improvement over no ranking that the confidence reaches
(1 = oracle, 0 = random). Also: how many pixels fusion's ``--min-conf`` (0.1) would drop, and
AbsRel of the pixels kept at 50 % / 80 % by confidence.

    python benchmarks/bench_confidence.py RUN PROJECT [RUN PROJECT ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from aacvp_cli.evaluation.confidence import sparsification
from aacvp_cli.evaluation.maps import GT_NESTED, collect_maps, read_depth


def pooled(run: Path, project: Path) -> tuple[np.ndarray, np.ndarray]:
    """(relative errors, confidences) of every pixel with ground truth and a prediction."""
    gt_files = collect_maps(project / "gt_depth", GT_NESTED)
    errors, confs = [], []
    for name, gt_file in gt_files.items():
        depth_file = run / "depth" / f"{name}.pfm"
        conf_file = run / "confidence" / f"{name}.pfm"
        if not depth_file.is_file() or not conf_file.is_file():
            continue
        gt, pred, conf = read_depth(gt_file), read_depth(depth_file), read_depth(conf_file)
        if pred.shape != gt.shape:
            raise SystemExit(f"{name}: prediction {pred.shape} vs ground truth {gt.shape}; "
                             "run at full size (synthetic projects)")
        ok = (gt > 0) & (pred > 0)
        errors.append(np.abs(pred[ok] - gt[ok]) / gt[ok])
        confs.append(conf[ok])
    if not errors:
        raise SystemExit(f"no depth map of {run} matches the ground truth of {project}")
    return np.concatenate(errors), np.concatenate(confs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", type=Path, help="RUN PROJECT [RUN PROJECT ...]")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give RUN PROJECT pairs")
    errors, confs = [], []
    for run, project in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        e, c = pooled(run, project)
        errors.append(e), confs.append(c)
    error, conf = np.concatenate(errors), np.concatenate(confs)
    print(f"{len(error):,} pixels from {len(errors)} runs; confidence median "
          f"{np.median(conf):.3f}, below 0.1: {np.mean(conf < 0.1):.3f}")
    print("| error | all pixels | AUC | oracle AUC | gain | kept 80 % | kept 50 % |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for label, values in (("AbsRel", error), ("outside 1 %", (error >= 0.01).astype(float))):
        s = sparsification(values, conf, steps=20)
        print(f"| {label} | {s.random_auc:.4f} | {s.auc:.4f} | {s.oracle_auc:.4f} | "
              f"{s.gain:.3f} | {s.curve[15]:.4f} | {s.curve[9]:.4f} |")


if __name__ == "__main__":
    main()
