"""``aacvp views``: source views and depth range of every reference image, and ``views.json``."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from aacvp_cli.cli.console import stdout_console
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import (
    DepthRangeOpt,
    ImagesOpt,
    JsonOpt,
    ModelOpt,
    NumSrcOpt,
    OutOpt,
    ProjectArg,
    RefOpt,
)

log = logging.getLogger("aacvp_cli.cli.views")


def _header(entry, error: float, limit: float) -> str:
    """One line per reference; ``error``: its sparse points' mean reprojection error (px)."""
    dmin, dmax = entry.depth_range
    text = (f"[bold]{entry.name}[/bold]  id {entry.image_id}  {entry.width}x{entry.height}  "
            f"depth {dmin:.4g} - {dmax:.4g} ({entry.depth_range_source})")
    if error == error:  # not NaN
        text += f"  sparse error {error:.2f} px"
        if error > limit:
            text += f" [red](above {limit:.2g} px: misregistered, left out of fusion)[/red]"
    return text


def _score_text(score: float) -> str:
    return f"{score:.1f}" if score >= 1 else f"{score:.2g}"


def _table(entry):
    from rich.table import Table

    table = Table(show_edge=False, pad_edge=False)
    for column in ("#", "source", "id", "score", "shared"):
        table.add_column(column, justify="left" if column == "source" else "right")
    for rank, src in enumerate(entry.sources, start=1):
        score = _score_text(src.score)
        table.add_row(str(rank), src.name, str(src.image_id), score, str(src.shared))
    if entry.fallback:
        table.caption = "some sources are nearby cameras (few shared sparse points)"
    return table


def register(app: typer.Typer) -> None:
    """Add the ``views`` command to ``app``."""

    @app.command("views")
    @handle_errors
    def views(
        project: ProjectArg = Path("."),
        ref: RefOpt = None,
        json_out: JsonOpt = False,
        images: ImagesOpt = None,
        model: ModelOpt = None,
        out: OutOpt = None,
        num_src: NumSrcOpt = None,
        depth_range: DepthRangeOpt = None,
    ) -> None:
        """Pick source views and depth ranges for every image; write views.json."""
        from aacvp_cli.io.views_json import ViewsFile, views_to_json
        from aacvp_cli.pipeline import views as plan_views

        result = plan_views(project, images, out, num_src, depth_range,
                            refs=None if ref is None else [ref], sparse_errors=not json_out,
                            model=model)
        entries = result.entries
        chosen = entries if result.shown is None else [entries[i] for i in result.shown]
        if json_out:
            typer.echo(views_to_json(ViewsFile(references=chosen)), nl=False)
            return
        for entry in chosen:
            error = result.errors.get(entry.name, float("nan"))
            stdout_console.print(_header(entry, error, result.error_limit), highlight=False)
            stdout_console.print(_table(entry))
            stdout_console.print()
