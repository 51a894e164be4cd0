"""The model card's quality numbers for one or more checkpoints, through the real CLI.

For each checkpoint: held-out synthetic scenes (``aacvp synth`` seeds from ``--synth-seed``,
2,000,000 unless told: the test scenes; the choosing command uses 2,100,000, 640x480,
``reconstruct --no-fuse`` then ``eval depth``: AbsRel and share within 1 %, and the
confidence's sparsification gain; AbsRel and within 1 % again on the pixels that at least two
of the sources see, the ones a plane sweep can match: ``error_breakdown.py``), and the
label-free sparse check (``eval sparse``, 4 digits) of the chosen projects, every image unless
``--refs-per-project`` limits it (spread references).
Extra ``reconstruct`` options (``--levels 3`` say) go after ``--``. Prints a Markdown table.

    python benchmarks/eval_weights.py W1.pt [W2.pt ...] --projects temple_ring dino_sparse_ring \
        [--data ../shared/data] [--synth-scenes 4] [--synth-seed 2000000] \
        [--synth-family clutter|object|facade] \
        [--refs-per-project fox_opencv=10] [-- ...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

from aacvp_cli.config import SYNTH_FAMILIES  # noqa: E402
from aacvp_cli.evaluation.confidence import sparsification  # noqa: E402
from benchmarks.bench_confidence import pooled  # noqa: E402
from benchmarks.error_breakdown import collect  # noqa: E402

AACVP = [str(Path(sys.executable).parent / "aacvp")]


def cli(*args) -> str:
    result = subprocess.run([*AACVP, *map(str, args)], capture_output=True, text=True)
    if result.returncode not in (0, 1):
        raise SystemExit(f"aacvp {' '.join(map(str, args))} failed:\n{result.stderr[-2000:]}")
    return result.stdout


def spread(names: list[str], count: int) -> list[str]:
    picks = np.linspace(0, len(names) - 1, count).round().astype(int)
    return [names[i] for i in sorted(set(picks))]


def registered(project: Path) -> list[str]:
    from aacvp_cli.scene.colmap import load_scene

    return [v.name for v in load_scene(project, check_images=False).views]


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="+", type=Path)
    parser.add_argument("--projects", nargs="*", default=[],
                        help="names under --data, or paths to other projects (such as "
                             "mixed_lighting.py's copies)")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--synth-scenes", type=int, default=4)
    parser.add_argument("--synth-seed", type=int, default=2_000_000,
                        help="seed of the first held-out scene: 2,000,000 are the test scenes, "
                             "choose checkpoints on another range (2,100,000)")
    parser.add_argument("--synth-family", default="clutter", choices=SYNTH_FAMILIES,
                        help="which family of held-out synthetic scenes (aacvp synth --family)")
    parser.add_argument("--refs-per-project", nargs="*", default=[],
                        help="NAME=COUNT: spread references of that project only")
    parser.add_argument("--work", type=Path, default=REPO / "work_out" / "eval_weights")
    args = parser.parse_args(argv)
    limits = dict(item.split("=") for item in args.refs_per_project)
    family = args.synth_family
    synth = args.work / ("synth" if family == "clutter" else f"synth_{family}")
    if args.synth_seed != 2_000_000:
        synth = synth.with_name(f"{synth.name}_seed{args.synth_seed}")
    last = synth / f"scene_{args.synth_scenes - 1:04d}" / "synth.json"
    if args.synth_scenes and not last.exists():
        cli("synth", synth, "--scenes", args.synth_scenes, "--views", 8, "--size", "640x480",
            "--seed", args.synth_seed, "--family", family)
    scenes = sorted(p for p in synth.glob("scene_*") if p.is_dir())[: args.synth_scenes]
    label = "synthetic" if family == "clutter" else f"synthetic {family}"
    header = ["weights", f"{label} AbsRel", f"{label} within 1 %",
              "seen by >= 2 sources: AbsRel / within 1 %", "confidence gain"]
    projects = [Path(p) if "/" in p else args.data / p for p in args.projects]
    header += [f"{p.name} within 1 %" for p in projects]
    print(f"reconstruct options: {' '.join(extra) or 'defaults'}")
    print("| " + " | ".join(header) + " | seconds |")
    print("|" + "---|" * (len(header) + 1))
    for weights in args.weights:
        tag = f"{weights.parent.name}_{weights.stem}" + ("_" + "_".join(extra) if extra else "")
        start, cells = time.monotonic(), [str(weights)]
        if scenes:
            sums, errors, confs = {"abs_rel": [], "within": []}, [], []
            for scene in scenes:
                run = args.work / tag / synth.name / scene.name
                cli("reconstruct", scene, "--out", run, "--no-fuse", "--weights", weights,
                    *extra)
                report = json.loads(cli("eval", "depth", run, scene / "gt_depth", "--json"))
                sums["abs_rel"].append(report["overall"]["abs_rel"])
                sums["within"].append(report["overall"]["within_1pct"])
                e, c = pooled(run, scene)
                errors.append(e), confs.append(c)
            gain = sparsification(np.concatenate(errors), np.concatenate(confs)).gain
            pixels = collect(args.work / tag / synth.name, synth)
            seen = pixels["rel"][pixels["visible"] >= 2]
            cells += [f"{np.mean(sums['abs_rel']):.4f}", f"{np.mean(sums['within']):.3f}",
                      f"{seen.mean():.4f} / {(seen < 0.01).mean():.3f}", f"{gain:.3f}"]
        else:
            cells += ["", "", "", ""]
        for project in projects:
            name = project.name
            run = args.work / tag / name
            refs = []
            if name in limits:
                refs = ["--refs", ",".join(spread(registered(project), int(limits[name])))]
            cli("reconstruct", project, "--out", run, "--no-fuse", "--weights", weights,
                *refs, *extra)
            skip = ["--skip-missing"] if refs else []
            report = json.loads(cli("eval", "sparse", project, run, "--json", *skip))
            cells.append(f"{report['overall']['within_1pct']:.4f}")
        print("| " + " | ".join(cells) + f" | {time.monotonic() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
