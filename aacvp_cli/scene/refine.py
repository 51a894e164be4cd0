"""Bundle adjustment of a project's sparse model, in the project's own frame and units: for
poses from SLAM, a tracker or another tool that reproject the sparse points poorly (the depth
network needs poses that agree with the images to about a pixel; README "Limitations").

pycolmap's global bundle adjustment with the intrinsics held fixed, then the similarity
(Umeyama on the camera centres, ``pycolmap.estimate_sim3d``) that puts the refined cameras back
onto the original ones: bundle adjustment leaves scale, rotation and position free (on the
kitchen it moved the scale by 1.2x), and depth ranges and outputs must stay in the user's units.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.scene.colmap import quiet_pycolmap, read_reconstruction

log = logging.getLogger(__name__)

#: Below this mean reprojection error (px) the poses already agree with the images; refining
#: them then gained nothing on the scenes measured and cost 0.19 of the temple's sparse check.
WELL_POSED_ERROR = 1.0


@dataclass(frozen=True)
class RefineReport:
    """What the refinement did: mean reprojection errors (px, recomputed from the poses),
    how far the camera centres moved (project units) and the cameras' extent (largest side of
    their bounding box, same units)."""

    images: int
    points: int
    error_before: float
    error_after: float
    moved_median: float
    moved_max: float
    extent: float


@contextlib.contextmanager
def _no_native_stderr():
    """File descriptor 2 to the null device while native code runs (Python's own
    ``sys.stderr`` is flushed first and comes back afterwards)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _centres(rec, ids: list[int]) -> np.ndarray:
    return np.array([rec.images[i].projection_center() for i in ids])


def refine_model(model_dir: Path, out_dir: Path) -> RefineReport:
    """Write the bundle-adjusted model of ``model_dir`` to ``out_dir`` (binary; written to a
    temporary folder beside it, then moved into place). ``InputError`` when the model has too
    few images or points to adjust."""
    import pycolmap

    rec = read_reconstruction(model_dir)
    ids = sorted(rec.images)
    if len(ids) < 3 or rec.num_points3D() < 10:
        raise InputError(f"The model in {model_dir} has {len(ids)} images and "
                         f"{rec.num_points3D()} points: too few to refine.")
    rec.update_point_3d_errors()  # the stored errors may be stale (edited poses)
    before, error_before = _centres(rec, ids), rec.compute_mean_reprojection_error()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    with quiet_pycolmap(), _no_native_stderr():  # glog's lines ignore minloglevel here
        pycolmap.bundle_adjustment(rec, options)
    back = pycolmap.estimate_sim3d(_centres(rec, ids), before)
    if back is None:
        raise InputError(f"The refined cameras of {model_dir} could not be aligned with the "
                         "original ones (are the camera centres all in one place?).")
    rec.transform(back)
    moved = np.linalg.norm(_centres(rec, ids) - before, axis=1)
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    partial = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    rec.write(str(partial))
    shutil.rmtree(out_dir, ignore_errors=True)
    partial.rename(out_dir)
    return RefineReport(len(ids), rec.num_points3D(), float(error_before),
                        float(rec.compute_mean_reprojection_error()), float(np.median(moved)),
                        float(moved.max()), float(np.ptp(before, axis=0).max()))


#: ``aacvp reconstruct --refine-poses`` values: refine when the poses reproject at
#: ``REFINE_FROM`` px or more (auto), always, or never.
POSE_MODES = ("auto", "on", "off")

#: ``--refine-poses auto`` refines from this mean reprojection error (px) up.
REFINE_FROM = WELL_POSED_ERROR

#: The record of a run folder's refined model (``RUN/refined/refine.json``).
RECORD_FILE = "refine.json"


@dataclass(frozen=True)
class PoseChoice:
    """The model a run's depth maps and fusion use: ``model_dir`` (the project's own or the
    refined copy), whether it is the refined one, one sentence saying why, and the
    refinement's report (None when nothing was refined)."""

    model_dir: Path
    refined: bool
    reason: str
    report: RefineReport | None = None

    def to_dict(self) -> dict:
        """run.json's ``poses`` entry."""
        entry = {"refined": self.refined, "model": str(self.model_dir), "reason": self.reason}
        if self.report is not None:
            entry["report"] = asdict(self.report)
        return entry


def reprojection_error(model_dir: Path) -> float:
    """Mean reprojection error (px) of the model's points, recomputed from its poses (the
    stored errors may be stale)."""
    rec = read_reconstruction(model_dir)
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def refined_dir(run_dir: Path) -> Path:
    """Where a run folder keeps its refined model (``OutputLayout.refined_dir``)."""
    return OutputLayout(Path(run_dir)).refined_dir


def write_record(out: Path, source: dict, report: RefineReport, in_use: bool) -> None:
    """``OUT/refine.json``: the fingerprint of the model refined, the report and whether the
    run folder's depth maps use the refined model."""
    from aacvp_cli.io.atomic import atomic_write_text

    record = {"source": source, "report": asdict(report), "in_use": in_use}
    atomic_write_text(Path(out) / RECORD_FILE, json.dumps(record, indent=2) + "\n")


def _read_record(out: Path) -> dict | None:
    try:
        record = json.loads((Path(out) / RECORD_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and "source" in record else None


def _report(record: dict) -> RefineReport | None:
    try:
        return RefineReport(**record["report"])
    except (KeyError, TypeError):
        return None


def choose_poses(model_dir: Path, image_dir: Path, run_dir: Path, mode: str) -> PoseChoice:
    """Decide which poses a run uses and refine them into ``RUN/refined`` when it is asked
    (``mode`` ``on``) or when they reproject at ``REFINE_FROM`` px or more (``auto``).

    A refined model already there is reused when it was made from this very model (same
    fingerprint of the model files and image folder). The record says afterwards whether the
    refined model is in use, so that ``fuse``, ``depth`` and ``eval sparse`` on the run folder
    follow the same choice (:func:`recorded_poses`).
    """
    from aacvp_cli.scene.undistort import model_fingerprint

    if mode not in POSE_MODES:
        raise InputError(f"--refine-poses {mode}: choose one of {', '.join(POSE_MODES)}.")
    out = refined_dir(run_dir)
    source = model_fingerprint(model_dir, image_dir)
    record = _read_record(out)
    reusable = (record is not None and record["source"] == source and _report(record) is not None
                and (out / "sparse" / "0").is_dir())
    if mode == "off":
        if record is not None and record.get("in_use"):
            write_record(out, record["source"], _report(record), in_use=False)
        return PoseChoice(Path(model_dir), False, "the project's own (--refine-poses off).")
    error = _report(record).error_before if reusable else reprojection_error(model_dir)
    if mode == "auto" and error < REFINE_FROM:
        if record is not None and record.get("in_use"):
            write_record(out, record["source"], _report(record), in_use=False)
        return PoseChoice(Path(model_dir), False,
                          f"the project's own: they reproject the sparse points at {error:.2f} "
                          f"px, below the {REFINE_FROM:g} px from which --refine-poses auto "
                          "refines them.")
    if reusable:
        report = _report(record)
    else:
        log.info("Bundle-adjusting the poses of %s (they reproject at %.2f px) into %s.",
                 model_dir, error, out)
        report = refine_model(model_dir, out / "sparse" / "0")
    write_record(out, source, report, in_use=True)
    why = ("--refine-poses on" if mode == "on" else
           f"--refine-poses auto refines from {REFINE_FROM:g} px")
    return PoseChoice(out / "sparse" / "0", True,
                      f"bundle-adjusted into {out} ({why}): the sparse points reproject at "
                      f"{report.error_after:.2f} px instead of {report.error_before:.2f}; "
                      f"the cameras moved a median {report.moved_median:.3g} "
                      f"({report.moved_median / max(report.extent, 1e-12):.1%} of their "
                      "extent).", report)


def recorded_poses(model_dir: Path, image_dir: Path, run_dir: Path) -> PoseChoice:
    """The poses a run folder's depth maps were made with: its refined model when the
    record says it is in use and it was made from this model, else the project's own (with a
    warning when the record is for another model: the maps are then of other poses)."""
    from aacvp_cli.scene.undistort import model_fingerprint

    out = refined_dir(run_dir)
    record = _read_record(out)
    if record is None or not record.get("in_use") or not (out / "sparse" / "0").is_dir():
        return PoseChoice(Path(model_dir), False, "the project's own.")
    if record["source"] != model_fingerprint(model_dir, image_dir):
        log.warning("%s was refined from another model than %s; using the project's own "
                    "poses (rerun `aacvp reconstruct` to refine again).", out, model_dir)
        return PoseChoice(Path(model_dir), False, "the project's own (the refined model in "
                          "the run folder is of another model).")
    return PoseChoice(out / "sparse" / "0", True, f"the run folder's, in {out}.",
                      _report(record))


def posed_project(project: Path, images: Path | None, run_dir: Path,
                  mode: str | None = None) -> tuple[Path, Path | None, PoseChoice]:
    """``(project, images, choice)`` to open for a run folder: the project as given, or its
    refined model with the project's image folder. ``mode`` None follows the run folder's
    record (``fuse``, ``depth``, ``eval sparse``); ``auto``/``on``/``off`` decide it
    (:func:`choose_poses`; ``reconstruct``)."""
    from aacvp_cli.scene.colmap import resolve_project

    paths = resolve_project(project, images)
    choice = (recorded_poses(paths.model_dir, paths.image_dir, run_dir) if mode is None
              else choose_poses(paths.model_dir, paths.image_dir, run_dir, mode))
    if not choice.refined:
        return Path(project), images, choice
    return choice.model_dir, paths.image_dir, choice
