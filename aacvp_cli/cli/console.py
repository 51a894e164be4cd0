"""The stderr console, logging set-up and the one progress-bar factory of the CLI."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from rich.console import Console
from rich.logging import RichHandler
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

#: Everything for people goes to stderr; stdout is kept for ``--json`` output.
console = Console(stderr=True)
#: stdout, for machine-readable output and tables a user may pipe.
stdout_console = Console()


@dataclass
class CliState:
    """Global flags of one invocation, set by the app callback."""

    verbosity: int = 0
    quiet: bool = False
    debug: bool = False


state = CliState()


def setup_logging(verbosity: int, quiet: bool) -> None:
    """Route the ``aacvp_cli`` logger to the stderr console.

    Levels: ``--quiet`` warnings only, default info, ``-v`` debug for aacvp, ``-vv`` debug for
    every library too.
    """
    level = logging.WARNING if quiet else (logging.DEBUG if verbosity >= 1 else logging.INFO)
    handler = RichHandler(
        console=console, show_time=verbosity >= 1, show_path=verbosity >= 2, markup=False
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbosity >= 2 else logging.WARNING)
    logging.getLogger("aacvp_cli").setLevel(level)


def make_progress(transient: bool = False) -> Progress:
    """The progress bar used by every long command: description, bar, n/N, elapsed, ETA."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
        console=console,
        transient=transient,
        disable=state.quiet,
    )


@contextmanager
def image_progress(label: str, total: int | None = None,
                   transient: bool = True) -> Iterator[Callable[[str], None]]:
    """A progress bar ``label`` (gone when it ends unless ``transient`` is False); yields the
    ``on_image(name)`` callback that advances it by one and shows the image's name."""
    with make_progress(transient=transient) as progress:
        task = progress.add_task(label, total=total, status="")
        yield lambda name: progress.update(task, advance=1, status=name)
