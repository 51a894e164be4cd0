"""``aacvp eval depth | cloud | sparse``: measure depth maps and clouds.

Importing this module stays cheap: numpy, open3d and the evaluation code are imported when a
command runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aacvp_cli.cli.console import image_progress, stdout_console
from aacvp_cli.cli.errors import handle_errors
from aacvp_cli.cli.options import ImagesOpt, JsonOpt, ModelOpt, ProjectArg, RunOpt
from aacvp_cli.cli.tables import cloud_table, depth_table, fmt, print_json, sparse_table
from aacvp_cli.errors import InputError

eval_app = typer.Typer(
    name="eval",
    help="Measure depth maps (against ground truth or the sparse points) and point clouds.",
    no_args_is_help=True,
)

BBox = tuple[float, float, float, float, float, float]


def _existing(path: Path, what: str) -> Path:
    if not path.exists():
        raise InputError(f"The {what} {path} does not exist; check the path.")
    return path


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
        print_json(report.to_dict())
        return
    stdout_console.print(depth_table(report))
    missing = [i.name for i in report.images if i.status != "ok"]
    if missing:
        stdout_console.print(f"* {len(missing)} without a prediction: counted against "
                             "completeness.", highlight=False)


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
    from aacvp_cli.evaluation.cloud import cloud_evaluation

    summary = cloud_evaluation(pred, gt, threshold=threshold, max_dist=max_dist, bbox=bbox,
                               samples=samples, plot=plot, plot_camera=plot_camera,
                               project=project).summary
    if json_out:
        print_json(summary)
        return
    stdout_console.print(cloud_table(summary))
    if plot is not None:
        stdout_console.print(f"Plots: {', '.join(summary['plots'])}", highlight=False)


@eval_app.command("sparse")
@handle_errors
def eval_sparse(
    project: ProjectArg = Path("."),
    run_arg: Annotated[Path | None, typer.Argument(
        metavar="[RUN]", help="Run folder with depth/ (default: PROJECT/aacvp); or --run.",
        show_default=False)] = None,
    run: RunOpt = None,
    images: ImagesOpt = None,
    model: ModelOpt = None,
    flag_drop: Annotated[float, typer.Option(
        "--flag-drop", help="Flag images whose within-1% share is this far below the median.")]
    = 0.2,
    skip_missing: Annotated[bool, typer.Option(
        "--skip-missing", help="Leave out images without a depth map (a run over --refs) "
        "instead of counting them as misses.")] = False,
    min_conf: Annotated[float | None, typer.Option(
        "--min-conf", help="Only depth with confidence >= this counts (the rest as misses: "
        "coverage falls, the median error is of what is kept).")] = None,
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
                              skip_missing=skip_missing, on_image=on_image, model=model,
                              min_conf=min_conf)
    if json_out:
        print_json(report.to_dict())
        return
    stdout_console.print(sparse_table(report))
    baseline = report.overall.to_dict()["baseline_within_1pct"]
    stdout_console.print(
        f"one constant depth per image would score {fmt(baseline, percent=True)} within 1%; "
        f"median image within 1%: {fmt(report.median_within_1pct, percent=True)}; flagged "
        f"images are more than {flag_drop:.0%} below it or have no depth map."
        + (f" {len(report.skipped)} images without a depth map left out." if report.skipped
           else "") + f" Points and cameras: {report.model}.", highlight=False)


def register(app: typer.Typer) -> None:
    """Add the ``eval`` group to ``app``."""
    app.add_typer(eval_app, name="eval")
