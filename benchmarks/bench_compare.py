"""Time the depth stage of this checkout against another commit, side by side, on one machine.

    python benchmarks/bench_compare.py REV [--project ../shared/data/temple_ring] [--refs 8]
        [--threads 2] [--repeats 1] [--precision auto|bf16|fp32]
        [--checkout-option=--no-photometric ...]

Both versions run the real CLI (``aacvp reconstruct --no-fuse --refs ...``) in their own
process, REV from a temporary ``git worktree`` (its code first on ``PYTHONPATH``),
alternating, on the same references, each with the weights shipped in its own tree (an older
version may not read a newer checkout's file; the weights' values do not change the time), so
nothing depends on the API either version has. From each run's ``run.json``: *cold* is the
first reference's seconds (features of the reference and all its sources computed inside the
timed region), *warm* the median of the others (their images mostly in the feature cache, as
in a project run); also the wall time of the process and its peak RSS. Prints a Markdown table
with the CPU's name and bf16 / AMX flags. ``--checkout-option`` (repeatable) passes an option to
this checkout's ``reconstruct`` only, e.g. ``--no-photometric`` to time the same work as a
version without the photometric step (59ec1b2).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from machine import cpu_flags, cpu_name  # noqa: E402


def registered(project: Path) -> list[str]:
    sys.path.insert(0, str(REPO))
    from aacvp_cli.scene.colmap import load_scene

    return [v.name for v in load_scene(project, check_images=False).views]


#: The child reports its own peak RSS on exit (``RUSAGE_CHILDREN`` only keeps the maximum).
LAUNCH = ("import atexit, resource, sys; atexit.register(lambda: sys.stderr.write("
          "'PEAK_RSS_KB=%d\\n' % resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)); "
          "import aacvp_cli; sys.stderr.write('CODE=%s\\n' % aacvp_cli.__file__); "
          "from aacvp_cli.cli.app import main; main()")


#: Builds a version's CPU kernels (where it has them) before it is timed: their one-time
#: compile would otherwise land in the first reference's seconds.
BUILD = ("try:\n    from aacvp_cli.network.cpu_kernels import load_kernel\nexcept ImportError:\n"
         "    pass\nelse:\n    load_kernel()")


def run_once(code: Path, project: Path, refs: list[str], threads: int, work: Path,
             precision: str = "auto", options: tuple[str, ...] = ()) -> dict:
    """One ``reconstruct --no-fuse`` with ``code`` first on the path; its timings."""
    out = work / "run"
    shutil.rmtree(out, ignore_errors=True)
    work.mkdir(parents=True, exist_ok=True)
    weights = code / "aacvp_cli" / "weights" / "aacvp_synthetic.pt"
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": str(threads)}
    subprocess.run([sys.executable, "-c", BUILD], env=env, cwd=work, check=True)
    command = [sys.executable, "-c", LAUNCH, "reconstruct", str(project), "--out", str(out),
               "--no-fuse", "--weights", str(weights), "--threads", str(threads),
               "--refs", ",".join(refs), "--precision", precision, *options]
    start = time.perf_counter()
    # cwd: not this checkout, whose folder would come first on the child's path
    result = subprocess.run(command, env=env, capture_output=True, text=True, cwd=work)
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"{code}: reconstruct failed:\n{result.stderr[-3000:]}")
    lines = result.stderr.splitlines()
    used = next(line[5:] for line in lines if line.startswith("CODE="))
    if not Path(used).resolve().is_relative_to(code.resolve()):
        raise SystemExit(f"the run meant for {code} imported {used}")
    peak_kb = int(next(line[12:] for line in lines if line.startswith("PEAK_RSS_KB=")))
    record = json.loads((out / "run.json").read_text())
    seconds = [record["references"][name]["seconds"] for name in refs
               if name in record["references"]]
    return {"cold": seconds[0], "warm": statistics.median(seconds[1:]) if len(seconds) > 1
            else float("nan"), "wall": wall, "peak_mb": peak_kb / 1024}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the commit to compare with (e.g. 59ec1b2)")
    parser.add_argument("--project", type=Path, default=REPO.parent / "shared" / "data" /
                        "temple_ring")
    parser.add_argument("--refs", type=int, default=8, help="consecutive references timed")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--precision", default="auto", help="auto, bf16 or fp32 (both versions)")
    parser.add_argument("--checkout-option", action="append", default=[],
                        help="an option for this checkout's reconstruct only (repeatable)")
    args = parser.parse_args()
    refs = registered(args.project)[: args.refs]
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "rev"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree),
                        args.rev], check=True, capture_output=True)
        # "checkout": this working tree, uncommitted changes included; REV by its short hash
        # (so ``HEAD`` as REV gets a row of its own)
        short = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.rev],
                               check=True, capture_output=True, text=True).stdout.strip()
        try:
            rows = {"checkout": [], short: []}
            for _ in range(args.repeats):
                for label, code, options in (("checkout", REPO, args.checkout_option),
                                             (short, tree, [])):
                    rows[label].append(run_once(code, args.project, refs, args.threads,
                                                Path(tmp) / label, args.precision,
                                                tuple(options)))
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                            str(tree)], capture_output=True)
    print(f"CPU: {cpu_name()} ({cpu_flags()}); {args.threads} threads; precision "
          f"{args.precision}; "
          f"{args.project.name}, {len(refs)} references, each version with its own weights"
          + (f"; checkout with {' '.join(args.checkout_option)}" if args.checkout_option
             else ""))
    print("| code | cold s/view | warm s/view | wall s | peak RSS MB |")
    print("|---|---|---|---|---|")
    for label, runs in rows.items():
        best = min(runs, key=lambda r: r["wall"])
        print(f"| {label} | {min(r['cold'] for r in runs):.2f} | "
              f"{min(r['warm'] for r in runs):.2f} | {best['wall']:.1f} | "
              f"{best['peak_mb']:.0f} |")


if __name__ == "__main__":
    main()
