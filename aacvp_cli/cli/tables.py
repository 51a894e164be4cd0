"""The tables and JSON of ``aacvp eval``: depth maps, clouds and the sparse check.

Importing this module stays cheap (rich and the standard library only).
"""

from __future__ import annotations

import json
import math

import typer


def fmt(value, digits: int = 4, percent: bool = False) -> str:
    """A number for a table: shares (``percent``) as fractions with 3 decimals; NaN as ``-``."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.3f}" if percent else f"{value:.{digits}g}"


def _table(columns, left=("image",)):
    from rich import box
    from rich.table import Table

    table = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, collapse_padding=True)
    for column in columns:
        table.add_column(column, justify="left" if column in left else "right",
                         no_wrap=column not in left, overflow="fold")
    return table


def print_json(data: dict) -> None:
    """``data`` as indented JSON on stdout; NaN and infinities become null."""
    def clean(obj):
        if isinstance(obj, float) and not math.isfinite(obj):
            return None
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [clean(v) for v in obj]
        return obj

    typer.echo(json.dumps(clean(data), indent=2))


def _length(metres: float) -> str:
    return f"<{metres * 100:g}cm" if metres < 1 else f"<{metres:g}m"


def depth_table(report):
    """``eval depth``: one row per image (``*``: no prediction), then the overall row."""
    thresholds = report.overall.thresholds
    columns = ["image", "AbsRel", "RMSE", "MAE", "d<1.25", "<1%"]
    columns += [_length(t) for t in thresholds] + ["complete"]
    table = _table(columns)

    def cells(summary):
        out = [fmt(summary[k]) for k in ("abs_rel", "rmse", "mae")]
        shares = ["delta_1.25", "within_1pct"] + [f"within_{t:g}m" for t in thresholds]
        out += [fmt(summary[k], percent=True) for k in shares]
        return out + [fmt(summary["completeness"], percent=True)]

    for item in report.images:
        name = item.name if item.status == "ok" else f"{item.name} *"
        table.add_row(name, *cells(item.sums.summary()))
    table.add_section()
    table.add_row(f"[bold]overall[/bold] ({len(report.images)})", *cells(report.overall.summary()))
    return table


def cloud_table(summary: dict):
    """``eval cloud``: the metrics of ``CloudResult.summary()``, one per row."""
    from rich.table import Table

    table = Table(show_edge=False, pad_edge=False, show_header=False)
    table.add_column("metric")
    table.add_column("value", justify="right")
    cut = "none" if summary["max_dist"] is None else fmt(summary["max_dist"])
    share = {k: fmt(summary[k], percent=True) for k in ("accuracy_outliers",
             "completeness_outliers", "precision", "recall", "f_score")}
    auto = " (auto: 0.5% of the reference diagonal)" if summary["threshold_auto"] else ""
    rows = [
        ("points", f"{summary['pred_points']:,} predicted, {summary['ref_points']:,} "
                   f"reference ({summary['reference']})"),
        ("accuracy mean / median", f"{fmt(summary['accuracy_mean'])} / "
                                   f"{fmt(summary['accuracy_median'])}"),
        ("completeness mean / median", f"{fmt(summary['completeness_mean'])} / "
                                       f"{fmt(summary['completeness_median'])}"),
        ("overall (acc + comp) / 2", fmt(summary["overall"])),
        (f"outliers above cut-off {cut}",
         f"{share['accuracy_outliers']} / {share['completeness_outliers']}"),
        (f"threshold{auto}", fmt(summary["threshold"])),
        ("precision / recall", f"{share['precision']} / {share['recall']}"),
        ("F-score", share["f_score"]),
    ]
    for name, value in rows:
        table.add_row(name, value)
    return table


def sparse_table(report):
    """``eval sparse``: one row per image with its flag, then the overall row."""
    table = _table(("image", "obs", "coverage", "<1%", "<2%", "<5%", "median rel", "flag"),
                   left=("image", "flag"))

    def cells(item):
        row = item.to_dict()
        return [f"{item.observations:,}", fmt(row["coverage"], percent=True),
                fmt(row["within_1pct"], percent=True), fmt(row["within_2pct"], percent=True),
                fmt(row["within_5pct"], percent=True), fmt(row["median_rel"], 3)]

    for item in report.images:
        flag = "[red]DISTRUST[/red]" if item.flagged else ("" if item.status == "ok"
                                                           else item.status)
        if item.status == "missing":
            flag = "[red]no depth map[/red]"
        table.add_row(item.name, *cells(item), flag)
    table.add_section()
    table.add_row("[bold]overall[/bold]", *cells(report.overall),
                  f"{sum(i.flagged for i in report.images)} flagged")
    return table
