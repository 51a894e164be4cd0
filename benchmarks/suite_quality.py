"""Quality rows of ``run_all.py``: synthetic held-out depth, the sparse-point check on every
project of ``../shared/data``, and the fused temple. Every command runs through the ``aacvp``
CLI in a subprocess (``Cli``), so a missing command becomes a "not available" row."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

#: Held-out synthetic seeds: training uses < 1,000,000, validation 1,000,000 and up.
HELDOUT_SEED = 2_000_000
#: Middlebury temple bbox (metres) from ../shared/data/README.md, used when it cannot be parsed.
TEMPLE_BBOX = (-0.0231, -0.0380, -0.0919, 0.0786, 0.1216, -0.0174)
#: Seconds kept for ``aacvp fuse`` at the end of the temple's step.
FUSE_RESERVE = 90.0
#: Seconds an evaluation (or a --help probe) may take.
EVAL_TIMEOUT = 180
LAUNCH = "import sys; from aacvp_cli.cli.app import main; sys.argv[0] = 'aacvp'; main()"


@dataclass
class Row:
    """One line of the results table."""

    name: str
    result: str
    settings: str
    seconds: float = 0.0
    status: str = "ok"


@dataclass
class Plan:
    """How much of each quality benchmark to run (see ``PLANS``)."""

    synth_scenes: int
    synth_views: int
    synth_size: str
    max_size: int | None  # None: reconstruct's own default (the model card's setting)
    temple_every: int
    refs: dict = field(default_factory=dict)  # project -> number of references


PLANS = {
    "quick": Plan(1, 4, "192x144", 320, 4,
                  {"dino_sparse_ring": 4, "kitchen_7scenes": 5, "fox_opencv": 3}),
    "default": Plan(2, 5, "256x192", 320, 2,
                    {"dino_sparse_ring": 8, "kitchen_7scenes": 10, "fox_opencv": 5}),
    "full": Plan(4, 6, "320x240", 640, 1,
                 {"dino_sparse_ring": 16, "kitchen_7scenes": 25, "fox_opencv": 10}),
    # The model card: `aacvp reconstruct` with default settings, every image of every project.
    "card": Plan(4, 8, "640x480", None, 1,
                 {"dino_sparse_ring": 16, "kitchen_7scenes": 100, "fox_opencv": 50}),
}


def run_bounded(cmd: list[str], timeout: float, cwd: Path | None = None):
    """``subprocess.run`` in a new session; past ``timeout`` the whole process group (the
    command and any workers it started) is killed and ``TimeoutExpired`` raised, carrying
    the output so far."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=cwd, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise subprocess.TimeoutExpired(cmd, timeout, output=out, stderr=err) from None
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


class Cli:
    """Runs ``aacvp`` subcommands before a deadline; remembers which commands exist.

    ``begin_step(seconds)`` sets a shorter deadline for the next step, so that one slow
    project cannot use up the time of the others. Evaluation calls (``bounded=False``) get
    ``EVAL_TIMEOUT`` whatever the deadline: they are quick, and a finished reconstruction
    should not go unevaluated.
    """

    def __init__(self, deadline: float, extra: dict[str, list[str]]) -> None:
        self.deadline, self.extra, self._known = deadline, extra, {}
        self.step_deadline = deadline

    def left(self) -> float:
        return min(self.deadline, self.step_deadline) - time.monotonic()

    def begin_step(self, seconds: float) -> None:
        self.step_deadline = time.monotonic() + seconds

    def has(self, command: str) -> bool:
        if command not in self._known:
            out = subprocess.run([sys.executable, "-c", LAUNCH, command, "--help"],
                                 capture_output=True, text=True, timeout=EVAL_TIMEOUT)
            self._known[command] = out.returncode == 0
        return self._known[command]

    def __call__(self, *args, bounded: bool = True) -> subprocess.CompletedProcess:
        """Run ``aacvp ARGS`` (plus the command's extra options); TimeoutExpired past the
        (step) deadline, or past ``EVAL_TIMEOUT`` when not ``bounded``."""
        args = [str(a) for a in args]
        limit = max(1.0, self.left()) if bounded else EVAL_TIMEOUT
        cmd = [sys.executable, "-c", LAUNCH, *args, *self.extra.get(args[0], [])]
        return run_bounded(cmd, limit)

    def evaluate(self, *args) -> tuple[dict | None, str]:
        """``(JSON output, "")`` of an ``aacvp eval ... --json`` call, or ``(None, why not)``."""
        try:
            done = self(*args, "--json", bounded=False)
        except subprocess.TimeoutExpired:
            return None, f"eval stopped after {EVAL_TIMEOUT} s"
        if done.returncode != 0:
            return None, f"eval: {_last_line(done.stderr)}"
        return json.loads(done.stdout), ""


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1][:160] if lines else "no output"


def _fmt(value, digits=3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _reconstruct(cli: Cli, project: Path, out: Path, args: list) -> str:
    """'' when it finished, else why not (the outputs written so far are kept)."""
    try:
        done = cli("reconstruct", project, "--out", out, *args)
    except subprocess.TimeoutExpired:
        return "reconstruct stopped at the step's time budget (finished images evaluated)"
    if done.returncode == 2:
        return f"input error: {_last_line(done.stderr)}"
    return "" if done.returncode == 0 else f"exit {done.returncode}: {_last_line(done.stderr)}"


def synthetic_heldout(cli: Cli, work: Path, plan: Plan) -> Row:
    """AbsRel and within 1 % of ``aacvp reconstruct`` on held-out ``aacvp synth`` scenes."""
    settings = (f"{plan.synth_scenes} scenes x {plan.synth_views} views {plan.synth_size}, "
                f"seeds {HELDOUT_SEED:,}+, mean over scenes")
    start = time.monotonic()
    missing = [c for c in ("synth", "reconstruct", "eval") if not cli.has(c)]
    if missing:
        return Row("synthetic held-out depth", "not available", settings, 0,
                   f"no `aacvp {missing[0]}`")
    scenes = work / "synth"
    try:
        made = cli("synth", scenes, "--scenes", plan.synth_scenes, "--views", plan.synth_views,
                   "--size", plan.synth_size, "--seed", HELDOUT_SEED)
    except subprocess.TimeoutExpired:
        made = subprocess.CompletedProcess([], 1, "", "stopped at the step's time budget")
    if made.returncode != 0:
        return Row("synthetic held-out depth", "failed", settings, time.monotonic() - start,
                   f"synth: {_last_line(made.stderr)}")
    metrics, notes = [], []
    for scene in sorted(p for p in scenes.iterdir() if (p / "synth.json").is_file()):
        run = work / "synth_runs" / scene.name
        note = _reconstruct(cli, scene, run, ["--no-fuse"])
        if note:
            notes.append(f"{scene.name}: {note}")
        if not (run / "depth").is_dir():
            continue
        data, why = cli.evaluate("eval", "depth", run, scene)
        if data is not None:
            metrics.append(data["overall"])
        else:
            notes.append(f"{scene.name}: {why}")
    seconds = time.monotonic() - start
    if not metrics:
        return Row("synthetic held-out depth", "not available", settings, seconds,
                   "; ".join(notes) or "no depth maps")
    mean = {k: sum(m[k] or 0.0 for m in metrics) / len(metrics)
            for k in ("abs_rel", "within_1pct", "completeness")}
    result = (f"AbsRel {_fmt(mean['abs_rel'], 4)}, within 1% {_fmt(mean['within_1pct'])}, "
              f"complete {_fmt(mean['completeness'])} ({len(metrics)} scenes)")
    return Row("synthetic held-out depth", result, settings, seconds,
               "ok" if not notes else "partial: " + "; ".join(notes))


def registered_names(project: Path) -> list[str]:
    """Registered image names of a project, sorted (read in-process with pycolmap)."""
    from aacvp_cli.scene.colmap import read_reconstruction, registered_images, resolve_project

    rec = read_reconstruction(resolve_project(project).model_dir)
    return sorted(im.name for im in registered_images(rec))


def pick_refs(names: list[str], count: int) -> list[str]:
    """``count`` names spread evenly over the sorted list (all when count >= len)."""
    if count >= len(names):
        return list(names)
    step = len(names) / count
    return [names[int(i * step)] for i in range(count)]


def sparse_row(cli: Cli, project: Path, run: Path, settings: str, seconds: float,
               note: str) -> Row:
    """The ``aacvp eval sparse`` row of one project's run."""
    name = f"sparse check: {project.name}"
    if not (run / "depth").is_dir():
        return Row(name, "not available", settings, seconds, note or "no depth maps")
    data, why = cli.evaluate("eval", "sparse", project, run, "--skip-missing")
    if data is None:
        return Row(name, "failed", settings, seconds, why)
    overall = data["overall"]
    result = (f"within 1% {_fmt(overall['within_1pct'])} / 2% {_fmt(overall['within_2pct'])} / "
              f"5% {_fmt(overall['within_5pct'])}, median rel {_fmt(overall['median_rel'], 4)}, "
              f"{overall['observations']:,} obs in {len(data['images'])} images, "
              f"{len(data['flagged'])} flagged; one constant depth per image: "
              f"{_fmt(overall['baseline_within_1pct'])} within 1%")
    return Row(name, result, settings, seconds, "ok" if not note else f"partial: {note}")


def temple_bbox(data: Path) -> tuple[float, ...]:
    """The temple bbox of ``data/README.md`` (or the known values)."""
    try:
        text = (data / "README.md").read_text()
    except OSError:
        return TEMPLE_BBOX
    number = r"(-?\d+\.\d+)"
    triple = rf"\({number}\s+{number}\s+{number}\)"
    match = re.search(rf"temple\s+{triple}\s+to\s+{triple}", text)
    return tuple(float(v) for v in match.groups()) if match else TEMPLE_BBOX


def fused_row(run: Path, data: Path, settings: str, seconds: float, note: str) -> Row:
    """Fused point count of the temple and the share of points inside its bbox."""
    import numpy as np

    from aacvp_cli.io.ply import read_ply

    cloud = run / "scene.ply"
    if not cloud.is_file():
        return Row("temple fused cloud", "not available", settings, seconds,
                   note or "no scene.ply (fusion not run or not available)")
    xyz = read_ply(cloud).xyz
    bbox = np.asarray(temple_bbox(data))
    inside = np.all((xyz >= bbox[:3]) & (xyz <= bbox[3:]), axis=1).mean() if len(xyz) else 0.0
    result = f"{len(xyz):,} points, {inside:.3f} inside the object's bbox"
    return Row("temple fused cloud", result, settings, seconds, "ok" if not note else note)


def _fuse(cli: Cli, project: Path, run: Path, reserve: float) -> str:
    """'' when ``aacvp fuse`` wrote ``run/scene.ply``, else why not."""
    if not cli.has("fuse"):
        return "no `aacvp fuse`"
    if not (run / "depth").is_dir():
        return "no depth maps to fuse"
    cli.step_deadline += reserve
    try:
        done = cli("fuse", project, "--run", run, "--no-preview")
    except subprocess.TimeoutExpired:
        return f"fuse stopped at the step's time budget ({reserve:.0f} s kept for it)"
    return "" if done.returncode == 0 else f"fuse exit {done.returncode}: " \
        f"{_last_line(done.stderr)}"


def project_rows(cli: Cli, project: Path, work: Path, data: Path, plan: Plan) -> list[Row]:
    """Reconstruct part of a project, then its sparse check (and fuse the temple: its depth
    stage stops ``FUSE_RESERVE`` seconds, at most 30 % of the step, before the step's deadline
    to leave time for it)."""
    temple = project.name == "temple_ring"
    names = registered_names(project)
    count = len(names) // plan.temple_every if temple else plan.refs.get(project.name, 5)
    refs = pick_refs(names, max(1, count))
    max_size = plan.max_size
    if max_size is not None and project.name == "fox_opencv":
        max_size = int(max_size * 1.5)
    size_text = "default --max-size" if max_size is None else f"--max-size {max_size}"
    settings = f"{len(refs)} of {len(names)} images, {size_text}"
    if not cli.has("reconstruct"):
        return [Row(f"sparse check: {project.name}", "not available", settings, 0,
                    "no `aacvp reconstruct`")]
    run = work / "runs" / f"{project.name}_{len(refs)}x{max_size or 'default'}"  # per plan
    args = ["--refs", ",".join(refs), "--no-fuse"]
    if max_size is not None:
        args = ["--max-size", max_size, *args]
    start = time.monotonic()
    reserve = min(FUSE_RESERVE, 0.3 * cli.left())
    if temple:
        cli.step_deadline -= reserve
    note = _reconstruct(cli, project, run, args)
    depth_seconds = time.monotonic() - start
    rows = [sparse_row(cli, project, run, settings, depth_seconds, note)]
    if temple:
        fuse_note = _fuse(cli, project, run, reserve)
        rows.append(fused_row(run, data, f"{settings}, aacvp fuse defaults",
                              time.monotonic() - start,
                              "; ".join(n for n in (note, fuse_note) if n)))
    return rows
