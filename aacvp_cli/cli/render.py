"""What the long commands show: a progress bar per pipeline stage and the summary of each stage.

:class:`StageBars` is the ``progress`` a pipeline step takes (``progress(stage)`` yields the
stage's callback) and :func:`show_stage` its ``on_stage``. Importing this module stays cheap
(rich only).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from rich.markup import escape

from aacvp_cli.cli.console import console, make_progress


class ProgressView:
    """The progress bar over references: n/N, ETA and s/view in its status column; a failed
    image is printed above the bar as it happens (unless ``echo_failures`` is False)."""

    def __init__(self, progress, label: str, echo_failures: bool = True):
        self.progress, self.label, self.task = progress, label, None
        self.echo_failures = echo_failures
        self.seconds: list[float] = []

    def __call__(self, event) -> None:
        if event.kind == "start":
            self.task = self.progress.add_task(self.label, total=event.total, status="")
            return
        if event.kind == "done":
            self.seconds.append(event.seconds)
        if event.kind == "failed" and self.echo_failures:
            console.print(f"[red]failed[/red] {escape(event.name)}: {escape(event.message)}",
                          highlight=False)
        mean = f"{sum(self.seconds) / len(self.seconds):.2f} s/view" if self.seconds else ""
        status = {"done": "", "skipped": "skipped ", "failed": "FAILED "}[event.kind]
        extra = f"  ({event.message})" if event.kind == "done" and event.message else ""
        self.progress.update(self.task, advance=1,
                             status=escape(f"{mean}  {status}{event.name}{extra}".strip()))


class StageBars:
    """``progress(stage)`` of the pipeline steps: one bar per stage while it runs.

    ``"depth"``: a :class:`ProgressView` (``echo_failures``: print failed images above it);
    ``"fusion"``: images fused of all; ``"adapt"``: time spent of ``adapt_minutes``, with the
    iteration, loss and held-out score. ``transient``: the bars go when their stage ends.
    """

    def __init__(self, echo_failures: bool = True, transient: bool = False,
                 adapt_minutes: float | None = None):
        self.echo_failures, self.transient = echo_failures, transient
        self.adapt_minutes = adapt_minutes

    @contextmanager
    def __call__(self, stage: str) -> Iterator:
        with make_progress(transient=self.transient) as progress:
            if stage == "depth":
                yield ProgressView(progress, "depth", self.echo_failures)
            elif stage == "fusion":
                task = progress.add_task("fusion", total=None, status="")
                yield lambda done, total, name: progress.update(task, completed=done,
                                                                total=total, status=name)
            elif stage == "adapt":
                yield self._adapt_step(progress)
            else:
                raise ValueError(f"no progress bar for the stage {stage!r}")

    def _adapt_step(self, progress):
        seconds = 60 * self.adapt_minutes
        task = progress.add_task("adapting", total=seconds, status="")

        def on_step(info: dict) -> None:
            if "status" in info:  # a phase after the fine-tuning (the depth-resolution check)
                progress.update(task, completed=seconds, status=info["status"])
                return
            progress.update(task, completed=min(info["elapsed"], seconds), status=(
                f"it {info['iteration']}  loss {info['loss']:.3f}  held-out within 1 % "
                f"{info['score']:.3f} (before {info['before']:.3f})"))

        return on_step


def show_stage(stage: str, result) -> None:
    """``on_stage`` of the pipeline steps: each stage's summary as it ends."""
    {"poses": print_poses, "adapt": print_adapt, "depth": print_summary,
     "fusion": print_cloud}[stage](result)


def print_poses(choice) -> None:
    """One line when the run uses refined poses, saying why (``scene.refine.PoseChoice``;
    the project's own poses are only recorded, in run.json)."""
    if choice.refined:
        console.print(f"[bold]refined poses[/bold] {escape(choice.reason)}", highlight=False)


def print_summary(summary) -> None:
    """The final table: images done / skipped / failed, s/view, peak memory, outputs."""
    from rich.table import Table

    table = Table(show_header=False, show_edge=False, pad_edge=False, box=None)
    table.add_column(style="bold")
    table.add_column()
    mean = summary.mean_seconds
    peak = f"{summary.peak_rss_mb:.0f} MB RSS"
    if summary.peak_device_mb is not None:
        peak += f", {summary.peak_device_mb:.0f} MB on the GPU"
    rows = [("images", f"{len(summary.done)} done, {len(summary.skipped)} skipped (finished "
             f"before), {len(summary.failed)} failed"),
            ("time", "-" if mean is None else f"{mean:.2f} s/view"),
            ("peak memory", peak),
            ("ran on", f"{summary.device}, {summary.precision}, {summary.levels + 1} levels"),
            ("outputs", f"{summary.out_dir}/{{depth,confidence,preview}}/, views.json, run.json")]
    for row in rows:
        table.add_row(*row)
    console.print(table)
    if summary.failed:
        failures = Table(title="failed images", title_justify="left", show_edge=False)
        failures.add_column("image")
        failures.add_column("reason", overflow="fold")
        for name, reason in summary.failed.items():
            failures.add_row(name, reason)
        console.print(failures)


def print_adapt(result) -> None:
    """The held-out score before and after an adaptation, and whether its weights were kept."""
    check = result.depth_check
    verdict = ("[green]kept[/green]: " + str(result.path)) if result.kept else (
        "[yellow]not kept[/yellow]: the held-out score did not improve"
        + (" at the depth stage's resolution" if check else "")
        + "; the original weights stay in use")
    console.print(
        f"held-out sparse points within 1 %: {result.before:.3f} before, {result.after:.3f} "
        f"after ({result.iterations} iterations, {result.minutes:.1f} min, "
        f"{result.held_out_points:,} held-out points)", highlight=False)
    if check:
        console.print(
            f"at the depth stage's resolution ({check['references']} references, "
            f"{check['observations']:,} held-out observations, {check['seconds']:.0f} s): "
            f"{check['before']:.3f} before, {check['after']:.3f} after", highlight=False)
    console.print(verdict, highlight=False)


def print_cloud(result) -> None:
    """The fused cloud's path and size (``reconstruct``)."""
    console.print(f"[bold]cloud[/bold]: {escape(str(result.cloud))} "
                  f"({result.num_points:,} points)",
                  highlight=False)
