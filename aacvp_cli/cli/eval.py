"""``aacvp eval depth | cloud | sparse``: measure depth maps and clouds.

Importing this module stays cheap: numpy, open3d and the evaluation code are imported when a
command runs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import image_progress, stdout_console
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import ImagesOpt, JsonOpt, ProjectArg, RunOpt
from aacvp_cli.errors import InputError

eval_app = typer.Typer(
    name="eval",
    help="Measure depth maps (against ground truth or the sparse points) and point clouds.",
    no_args_is_help=True,
)

BBox = tuple[float, float, float, float, float, float]


def _fmt(value, digits: int = 4, percent: bool = False) -> str:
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


def _json(data: dict) -> None:
    def clean(obj):
        if isinstance(obj, float) and not math.isfinite(obj):
            return None
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [clean(v) for v in obj]
        return obj

    typer.echo(json.dumps(clean(data), indent=2))


def _existing(path: Path, what: str) -> Path:
    if not path.exists():
        raise InputError(f"The {what} {path} does not exist; check the path.")
    return path


def _length(metres: float) -> str:
    return f"<{metres * 100:g}cm" if metres < 1 else f"<{metres:g}m"


def _depth_table(report):
    thresholds = report.overall.thresholds
    columns = ["image", "AbsRel", "RMSE", "MAE", "d<1.25", "<1%"]
    columns += [_length(t) for t in thresholds] + ["complete"]
    table = _table(columns)

    def cells(summary):
        out = [_fmt(summary[k]) for k in ("abs_rel", "rmse", "mae")]
        shares = ["delta_1.25", "within_1pct"] + [f"within_{t:g}m" for t in thresholds]
        out += [_fmt(summary[k], percent=True) for k in shares]
        return out + [_fmt(summary["completeness"], percent=True)]

    for item in report.images:
        name = item.name if item.status == "ok" else f"{item.name} *"
        table.add_row(name, *cells(item.sums.summary()))
    table.add_section()
    table.add_row(f"[bold]overall[/bold] ({len(report.images)})", *cells(report.overall.summary()))
    return table


@eval_app.command("depth")
@handle_errors
def eval_depth(
    pred: Annotated[Path, typer.Argument(help="Run folder (with depth/), folder of .pfm or COLMAP "
                                         ".bin depth maps, or one map.")],
    gt: Annotated[Path, typer.Argument(help="Ground truth: folder (or project with gt_depth/) of "
                                       ".pfm or 16-bit .png maps, or one map.")],
    gt_scale: Annotated[float | None, typer.Option(
        "--gt-scale", help="16-bit PNG units per metre (default: depth_scale.json beside them).")]
    = None,
    thresholds: Annotated[str, typer.Option(
        "--thresholds", help="Absolute error thresholds in metres, comma separated.")]
    = "0.02,0.05,0.1",
    min_conf: Annotated[float | None, typer.Option(
        "--min-conf", help="Only pixels with confidence >= this count as predicted.")] = None,
    json_out: JsonOpt = False,
) -> None:
    """Depth maps against ground truth: AbsRel, RMSE, MAE, delta<1.25, shares, completeness."""
    from aacvp_cli.evaluation.depth import evaluate_depth
    from aacvp_cli.evaluation.metrics import parse_thresholds

    try:
        levels = parse_thresholds(thresholds)
    except ValueError:
        raise InputError(f"--thresholds must be positive numbers separated by commas, e.g. "
                         f"0.02,0.05,0.1 (got '{thresholds}').") from None
    _existing(pred, "prediction folder")
    _existing(gt, "ground-truth folder")
    with image_progress("eval depth") as on_image:
        report = evaluate_depth(pred, gt, gt_scale=gt_scale, thresholds=levels,
                                min_conf=min_conf, on_image=on_image)
    if json_out:
        _json(report.to_dict())
        return
    stdout_console.print(_depth_table(report))
    missing = [i.name for i in report.images if i.status != "ok"]
    if missing:
        stdout_console.print(f"* {len(missing)} without a prediction: counted against "
                             "completeness.", highlight=False)


def _cloud_table(summary: dict):
    from rich.table import Table

    table = Table(show_edge=False, pad_edge=False, show_header=False)
    table.add_column("metric")
    table.add_column("value", justify="right")
    cut = "none" if summary["max_dist"] is None else _fmt(summary["max_dist"])
    share = {k: _fmt(summary[k], percent=True) for k in ("accuracy_outliers",
             "completeness_outliers", "precision", "recall", "f_score")}
    auto = " (auto: 0.5% of the reference diagonal)" if summary["threshold_auto"] else ""
    rows = [
        ("points", f"{summary['pred_points']:,} predicted, {summary['ref_points']:,} "
                   f"reference ({summary['reference']})"),
        ("accuracy mean / median", f"{_fmt(summary['accuracy_mean'])} / "
                                   f"{_fmt(summary['accuracy_median'])}"),
        ("completeness mean / median", f"{_fmt(summary['completeness_mean'])} / "
                                       f"{_fmt(summary['completeness_median'])}"),
        ("overall (acc + comp) / 2", _fmt(summary["overall"])),
        (f"outliers above cut-off {cut}",
         f"{share['accuracy_outliers']} / {share['completeness_outliers']}"),
        (f"threshold{auto}", _fmt(summary["threshold"])),
        ("precision / recall", f"{share['precision']} / {share['recall']}"),
        ("F-score", share["f_score"]),
    ]
    for name, value in rows:
        table.add_row(name, value)
    return table


@eval_app.command("cloud")
@handle_errors
def eval_cloud(
    pred: Annotated[Path, typer.Argument(help="Predicted point cloud (.ply).")],
    gt: Annotated[Path, typer.Argument(help="Reference point cloud or mesh (.ply, .obj, ...).")],
    threshold: Annotated[float | None, typer.Option(
        "--threshold", help="Distance for precision / recall / F-score, in the clouds' units "
        "(default 0.5% of the reference's bounding-box diagonal).")] = None,
    max_dist: Annotated[float | None, typer.Option(
        "--max-dist", help="Outlier cut-off: distances above it are left out of mean / median.")]
    = None,
    bbox: Annotated[BBox | None, typer.Option(
        "--bbox", help="Keep only points inside: XMIN YMIN ZMIN XMAX YMAX ZMAX.")] = None,
    samples: Annotated[int, typer.Option("--samples", min=1000, help="Points sampled on a "
                                         "reference mesh.")] = 1_000_000,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Folder for histogram.png and error.png (cloud coloured by error).")]
    = None,
    plot_camera: Annotated[str | None, typer.Option(
        "--plot-camera", help="Draw error.png through this image's camera (name or id) of "
        "--project, instead of orthographically.")] = None,
    project: Annotated[Path, typer.Option("--project", help="COLMAP project of --plot-camera.")]
    = Path("."),
    json_out: JsonOpt = False,
) -> None:
    """A cloud against a reference: accuracy, completeness, overall, precision/recall/F-score."""
    from aacvp_cli.evaluation.cloud import evaluate_cloud

    camera = _plot_camera(project, plot_camera) if plot_camera is not None else None
    if plot is not None:
        from aacvp_cli.io.atomic import ensure_writable_dir

        ensure_writable_dir(plot)
    result, pred_xyz, ref_xyz = evaluate_cloud(pred, gt, threshold=threshold, max_dist=max_dist,
                                               bbox=bbox, samples=samples)
    summary = result.summary()
    if plot is not None:
        from aacvp_cli.evaluation.cloud_plot import write_error_image, write_histogram

        write_histogram(plot / "histogram.png", result.accuracy, result.completeness,
                        result.threshold, max_dist)
        write_error_image(plot / "error.png", pred_xyz, result.accuracy, ref_xyz,
                          result.completeness, result.threshold, camera)
        summary["plots"] = [str(plot / "histogram.png"), str(plot / "error.png")]
    if json_out:
        _json(summary)
        return
    stdout_console.print(_cloud_table(summary))
    if plot is not None:
        stdout_console.print(f"Plots: {', '.join(summary['plots'])}", highlight=False)


def _plot_camera(project: Path, image: str):
    """``(K, cam_from_world, (W, H))`` of one registered image (distortion ignored)."""
    import numpy as np

    from aacvp_cli.scene.colmap import read_reconstruction, registered_images, resolve_project

    rec = read_reconstruction(resolve_project(project).model_dir)
    for im in registered_images(rec):
        if im.name == image or str(im.image_id) == image:
            cam = rec.cameras[im.camera_id]
            cam_from_world = np.eye(4)
            cam_from_world[:3, :] = im.cam_from_world().matrix()
            K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
            return K, cam_from_world, (int(cam.width), int(cam.height))
    raise InputError(f"The image '{image}' is not a registered image of {project}; run "
                     "`aacvp views` to list them.")


def _sparse_table(report):
    table = _table(("image", "obs", "coverage", "<1%", "<2%", "<5%", "median rel", "flag"),
                   left=("image", "flag"))

    def cells(item):
        row = item.to_dict()
        return [f"{item.observations:,}", _fmt(row["coverage"], percent=True),
                _fmt(row["within_1pct"], percent=True), _fmt(row["within_2pct"], percent=True),
                _fmt(row["within_5pct"], percent=True), _fmt(row["median_rel"], 3)]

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


@eval_app.command("sparse")
@handle_errors
def eval_sparse(
    project: ProjectArg = Path("."),
    run_arg: Annotated[Path | None, typer.Argument(
        metavar="[RUN]", help="Run folder with depth/ (default: PROJECT/aacvp); or --run.",
        show_default=False)] = None,
    run: RunOpt = None,
    images: ImagesOpt = None,
    flag_drop: Annotated[float, typer.Option(
        "--flag-drop", help="Flag images whose within-1% share is this far below the median.")]
    = 0.2,
    skip_missing: Annotated[bool, typer.Option(
        "--skip-missing", help="Leave out images without a depth map (a run over --refs) "
        "instead of counting them as misses.")] = False,
    json_out: JsonOpt = False,
) -> None:
    """Each depth map against its image's own sparse points (no ground truth needed)."""
    from aacvp_cli.evaluation.sparse import sparse_check

    _existing(project, "project folder")
    if run_arg is not None and run is not None and run_arg != run:
        raise InputError("Pass the run folder once: as RUN or as --run.")
    run = run if run is not None else run_arg
    with image_progress("eval sparse") as on_image:
        report = sparse_check(project, run, images=images, flag_drop=flag_drop,
                              skip_missing=skip_missing, on_image=on_image)
    if json_out:
        _json(report.to_dict())
        return
    stdout_console.print(_sparse_table(report))
    baseline = report.overall.to_dict()["baseline_within_1pct"]
    stdout_console.print(
        f"one constant depth per image would score {_fmt(baseline, percent=True)} within 1%; "
        f"median image within 1%: {_fmt(report.median_within_1pct, percent=True)}; flagged "
        f"images are more than {flag_drop:.0%} below it or have no depth map."
        + (f" {len(report.skipped)} images without a depth map left out." if report.skipped
           else ""), highlight=False)


def register(app: typer.Typer) -> None:
    """Add the ``eval`` group to ``app``."""
    app.add_typer(eval_app, name="eval")
