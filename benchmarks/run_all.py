"""The benchmark suite: quality rows, then every speed/memory benchmark script, in one table.

    python benchmarks/run_all.py [--quick | --full] [--weights PATH] [--budget 1140]

Quality rows (through the ``aacvp`` CLI in subprocesses, outputs under ``--work``, never in
the data folder): synthetic held-out depth (``aacvp synth`` seeds >= 2,000,000, then
``reconstruct`` and ``eval depth``), ``eval sparse`` on every project of ``../shared/data``
(a spread subset of references at a reduced ``--max-size``; see the settings column), and the
fused temple (point count, share inside the object's bounding box). Then each benchmark script
of this folder that exists (``bench_*.py``; ``--quick`` when the script has it, else short
arguments; their own defaults with ``--full``) under a time budget. A missing command or
script becomes a "not available" row; a step past its budget is stopped and reported.
Prints the table and writes ``benchmarks/results.md`` with the machine, versions and date.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu_name
from suite_quality import PLANS, Cli, Row, project_rows, run_bounded, synthetic_heldout

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: Cheap scripts first, so that the time left after them goes to the heavy ones.
SPEED_SCRIPTS = ("bench_views.py", "bench_synth.py", "bench_fusion.py", "bench_network.py",
                 "bench_reconstruct.py")
HEAVY = ("bench_network.py", "bench_reconstruct.py")
#: Arguments that keep the scripts without a --quick flag short.
SHORT_ARGS = {"bench_synth.py": ["--scenes", "1"], "bench_views.py": ["--sizes", "500", "2000"],
              "bench_reconstruct.py": ["--views", "3"]}
#: Seconds a (heavy, light) speed script gets at most; in all they get at most SPEED_SHARE of
#: the budget up front, plus whatever the quality rows left.
SCRIPT_BUDGET = {"quick": (90, 60), "default": (180, 90), "full": (400, 400),
                 "card": (400, 400)}
SPEED_SHARE = 0.4


def script_args(script: Path, short: bool, weights: Path | None) -> list[str]:
    """With ``short``: ``--quick`` when the script has it, else ``SHORT_ARGS``; the script's
    own defaults otherwise. Plus ``--weights`` when given and the script takes it."""
    source = script.read_text()
    args = []
    if short:
        args = ["--quick"] if '"--quick"' in source else SHORT_ARGS.get(script.name, [])
    if weights is not None and '"--weights"' in source:
        args = [*args, "--weights", str(weights)]
    return args


def speed_rows(scripts: list[Path], deadline: float, caps: tuple[float, float], short: bool,
               weights: Path | None = None):
    """(rows, {script: output}) of the benchmark scripts, each under its cap (heavy, light)."""
    rows, outputs = [], {}
    for script in scripts:
        left = deadline - time.monotonic()
        if left < 20:
            rows.append(Row(script.name, "skipped", "", 0, "time budget used up"))
            continue
        args = script_args(script, short, weights)
        cap = caps[0] if script.name in HEAVY else caps[1]
        start = time.monotonic()
        try:
            done = run_bounded([sys.executable, str(script), *args], min(cap, left), REPO)
            status = "ok" if done.returncode == 0 else f"exit {done.returncode}"
            text = done.stdout if done.returncode == 0 else done.stdout + done.stderr[-3000:]
        except subprocess.TimeoutExpired as exc:
            status = f"stopped after {min(cap, left):.0f} s"
            text = exc.stdout or ""
        outputs[script.name] = text
        lines = [line for line in text.splitlines() if line.strip()]
        result = f"see section below ({len(lines)} lines)" if lines else "no output"
        rows.append(Row(script.name, result, " ".join(args) or "defaults",
                        time.monotonic() - start, status))
    return rows, outputs


def _memory_gb() -> str:
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        return f"{kb / 2**20:.0f} GB RAM"
    except (OSError, ValueError, IndexError):
        return "RAM unknown"


def _versions() -> str:
    import importlib.metadata as md

    parts = [f"python {platform.python_version()}"]
    for dist in ("aacvp", "torch", "numpy", "open3d", "pycolmap", "opencv-python-headless"):
        try:
            parts.append(f"{dist} {md.version(dist)}")
        except md.PackageNotFoundError:
            pass
    commit = subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"],
                            capture_output=True, text=True).stdout.strip()
    return ", ".join(parts) + (f", git {commit}" if commit else "")


def _weights_line(weights: Path | None) -> str:
    if weights is None:
        shipped = sorted((REPO / "aacvp_cli" / "weights").glob("*.pt"))
        if not shipped:
            return "weights: the shipped checkpoint (missing in this checkout)"
        weights = shipped[0]
    try:
        digest = hashlib.sha256(Path(weights).read_bytes()).hexdigest()[:12]
    except OSError:
        return f"weights: {weights} (unreadable)"
    return f"weights: {weights} (sha256 {digest})"


def table(rows: list[Row]) -> str:
    """The markdown table of ``rows``."""
    lines = ["| benchmark | result | settings | time | status |", "|---|---|---|---|---|"]
    for row in rows:
        cells = [row.name, row.result, row.settings, f"{row.seconds:.0f} s", row.status]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)


def report(rows, outputs, args, header: dict) -> str:
    """The text of ``results.md``."""
    parts = ["# aacvp benchmark results", "",
             f"- date: {header['date']}",
             f"- machine: {cpu_name()}, {os.cpu_count()} cores, {_memory_gb()}; load average "
             f"{header['load_start']:.1f} at the start, {os.getloadavg()[0]:.1f} at the end",
             f"- versions: {_versions()}",
             f"- {_weights_line(args.weights)}",
             f"- command: `python benchmarks/{' '.join(header['argv'])}` "
             f"(plan `{header['plan']}`, {header['total']:.0f} s in all)", "",
             table(rows), ""]
    for name, text in outputs.items():
        parts += [f"## {name}", "", "```text", text.rstrip(), "```", ""]
    return "\n".join(parts)


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="smallest plan (a few minutes)")
    mode.add_argument("--full", action="store_true", help="every temple view at 640 px, more "
                      "references elsewhere (needs a fast machine for the 20 min budget)")
    mode.add_argument("--card", action="store_true", help="the model card's quality numbers: "
                      "reconstruct's default settings, every image of every project (about 40 "
                      "min on 2 cores; use with --no-speed and --budget 3300)")
    parser.add_argument("--weights", type=Path, help="checkpoint (default: the shipped one)")
    parser.add_argument("--max-size", type=int, help="override the plan's --max-size")
    parser.add_argument("--threads", type=int, help="torch threads for reconstruct")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--work", type=Path, help="work folder (default: a new temp folder)")
    parser.add_argument("--out", type=Path, default=HERE / "results.md")
    parser.add_argument("--budget", type=float, default=1140, help="seconds for everything")
    parser.add_argument("--no-speed", action="store_true", help="skip the bench_*.py scripts")
    parser.add_argument("--no-quality", action="store_true", help="skip the quality rows")
    return parser.parse_args()


#: Share of the quality time each step gets (the temple also fuses).
STEP_WEIGHTS = {"synthetic": 1.0, "temple_ring": 2.0}


def _guarded(name: str, step) -> list[Row]:
    """Run one step; an unexpected error becomes a "failed" row instead of ending the suite."""
    try:
        return step()
    except Exception as exc:  # noqa: BLE001 - the table must be written whatever happens
        return [Row(name, "failed", "", 0, f"{type(exc).__name__}: {str(exc)[:150]}")]


def quality_rows(args, plan_name: str, deadline: float) -> list[Row]:
    """Synthetic held-out, then the projects of ``--data`` (temple first), each step with its
    share of the time left (``STEP_WEIGHTS``, 1 for the other projects)."""
    plan = PLANS[plan_name]
    if args.max_size:
        plan = dataclasses.replace(plan, max_size=args.max_size)
    extra = [*(["--weights", str(args.weights)] if args.weights else []),
             *(["--threads", str(args.threads)] if args.threads else [])]
    cli = Cli(deadline, {"reconstruct": extra})
    work = args.work or Path(tempfile.mkdtemp(prefix="aacvp-bench-"))
    print(f"work folder: {work}", file=sys.stderr)
    projects = sorted((p for p in args.data.iterdir() if (p / "sparse").is_dir()),
                      key=lambda p: (p.name != "temple_ring", p.name)) \
        if args.data.is_dir() else []
    steps = [("synthetic", None)] + [(p.name, p) for p in projects]
    weights = [STEP_WEIGHTS.get(name, 1.0) for name, _ in steps]
    rows: list[Row] = []
    for k, (name, project) in enumerate(steps):
        cli.step_deadline = deadline
        if cli.left() < 30:
            rows.append(Row(f"sparse check: {name}", "skipped", "", 0, "time budget used up"))
            continue
        cli.begin_step(cli.left() * weights[k] / sum(weights[k:]))
        print(f"{name}: {cli.left():.0f} s ...", file=sys.stderr)
        if project is None:
            rows += _guarded("synthetic held-out depth",
                             lambda: [synthetic_heldout(cli, work, plan)])
        else:
            rows += _guarded(f"sparse check: {name}",
                             lambda p=project: project_rows(cli, p, work, args.data, plan))
    if not projects:
        rows.append(Row("sparse check", "not available", str(args.data), 0,
                        f"no projects in {args.data} (absent data skipped)"))
    return rows


def main() -> None:
    args = _parse()
    plan_name = ("quick" if args.quick else "full" if args.full else "card" if args.card
                 else "default")
    start = time.monotonic()
    header = {"date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
              "load_start": os.getloadavg()[0], "argv": [Path(sys.argv[0]).name, *sys.argv[1:]],
              "plan": plan_name}
    scripts = [] if args.no_speed else [HERE / s for s in SPEED_SCRIPTS if (HERE / s).is_file()]
    caps = SCRIPT_BUDGET[plan_name]
    reserved = min(sum(caps[0] if s.name in HEAVY else caps[1] for s in scripts),
                   SPEED_SHARE * args.budget)
    rows = [] if args.no_quality else quality_rows(args, plan_name,
                                                   start + args.budget - reserved)
    missing = [s for s in SPEED_SCRIPTS if not (HERE / s).is_file()]
    speed, outputs = speed_rows(scripts, start + args.budget, caps, not args.full, args.weights)
    rows += speed + [Row(s, "not available", "", 0, "script not written yet") for s in missing
                     if not args.no_speed]
    header["total"] = time.monotonic() - start
    print(table(rows))
    from aacvp_cli.io.atomic import atomic_write_text

    atomic_write_text(args.out, report(rows, outputs, args, header))
    print(f"wrote {args.out} ({header['total']:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
