"""Bundle adjustment of a project's sparse model, in the project's own frame and units, and
which poses a run folder uses: for poses from SLAM, a tracker or another tool that reproject
the sparse points poorly (the depth network needs poses that agree with the images to well
under a pixel; README "Poses").

Every pose: pycolmap's global bundle adjustment with the intrinsics held fixed, then the
similarity (Umeyama on the camera centres, ``pycolmap.estimate_sim3d``) that puts the refined
cameras back onto the original ones (bundle adjustment leaves scale, rotation and position
free; on the kitchen it moved the scale by 1.2x). Some poses: the same with every other pose
held fixed, which keeps the frame by itself. ``choose_poses`` decides for ``aacvp
reconstruct --refine-poses``; ``posed_project`` is what every step opening a run folder's
project goes through, so that depth maps, fusion, adaptation and the sparse check agree.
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
from aacvp_cli.scene.colmap import observations, quiet_pycolmap, read_reconstruction

log = logging.getLogger(__name__)

#: Poses whose images reproject their own sparse points at this many pixels or more (mean)
#: are worth refining (``--refine-poses auto`` refines them; ``refine-poses`` warns below it):
#: the network loses about 4 % of its accurate synthetic pixels at 0.7 px, 17 % at 1.0 px
#: (README "Poses").
REFINE_FROM = 1.0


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
    refined_images: int | None = None  # poses refined (the others held fixed)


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


def image_errors(rec) -> dict[int, float]:
    """Mean reprojection error (px) of each registered image's own observations, from its
    pose and camera (distortion included; NaN for an image that observes no point)."""
    errors = {}
    for image_id, image in rec.images.items():
        if not image.has_pose:
            continue
        xy, point_ids = observations(image)
        if not len(xy):
            errors[image_id] = float("nan")
            continue
        xyz = np.array([rec.points3D[i].xyz for i in point_ids])
        pose = image.cam_from_world().matrix()
        cam = xyz @ pose[:, :3].T + pose[:, 3]
        uv = rec.cameras[image.camera_id].img_from_cam(cam)
        errors[image_id] = float(np.linalg.norm(uv - xy, axis=1).mean())
    return errors


def refine_model(model_dir: Path, out_dir: Path,
                 images: set[int] | None = None) -> RefineReport:
    """Write the bundle-adjusted model of ``model_dir`` to ``out_dir`` (binary; written to a
    temporary folder beside it, then moved into place). ``InputError`` when the model has too
    few images or points to adjust.

    ``images`` None: every pose is refined (global bundle adjustment, then the similarity
    back onto the original camera centres). Else only those images' poses are refined, with
    every other pose held fixed (they keep the frame and the units; at least two must stay).
    The points are refined either way; the intrinsics never are."""
    import pycolmap

    rec = read_reconstruction(model_dir)
    ids = sorted(i for i, image in rec.images.items() if image.has_pose)
    if len(ids) < 3 or rec.num_points3D() < 10:
        raise InputError(f"The model in {model_dir} has {len(ids)} images and "
                         f"{rec.num_points3D()} points: too few to refine.")
    if images is not None and len(set(ids) - set(images)) < 2:
        images = None  # fewer than two fixed poses cannot hold the frame: refine them all
    rec.update_point_3d_errors()  # the stored errors may be stale (edited poses)
    before, error_before = _centres(rec, ids), rec.compute_mean_reprojection_error()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    with quiet_pycolmap(), _no_native_stderr():  # glog's lines ignore minloglevel here
        if images is None:
            pycolmap.bundle_adjustment(rec, options)
        else:
            config = pycolmap.BundleAdjustmentConfig()
            for image_id in ids:
                config.add_image(image_id)
                if image_id not in images:
                    config.set_constant_rig_from_world_pose(rec.images[image_id].frame_id)
            for camera_id in {rec.images[i].camera_id for i in ids}:
                config.set_constant_cam_intrinsics(camera_id)
            pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    if images is None:
        back = pycolmap.estimate_sim3d(_centres(rec, ids), before)
        if back is None:
            raise InputError(f"The refined cameras of {model_dir} could not be aligned with "
                             "the original ones (are the camera centres all in one place?).")
        rec.transform(back)
    rec.update_point_3d_errors()  # the adjuster itself does not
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
                        float(moved.max()), float(np.ptp(before, axis=0).max()),
                        len(ids) if images is None else len(images))


#: ``aacvp reconstruct --refine-poses`` values: refine where images reproject at
#: ``REFINE_FROM`` px or more (auto), every pose (on), or never (off).
POSE_MODES = ("auto", "on", "off")

#: ``--refine-poses auto`` keeps a refined pose only where it cuts its image's reprojection
#: error to this share or less: a pose that is the cause leaves only the keypoint noise (on
#: synthetic scenes and pavilion_chair with turned cameras: 0.10-0.28 of the error before).
EXPLAINED = 0.5

#: Why the project's own poses were kept, by the record's outcome.
KEPT_REASONS = {
    "off": "the project's own (--refine-poses off).",
    "well posed": (f"the project's own: no image reprojects its points at {REFINE_FROM:g} px "
                   "or more, where --refine-poses auto starts."),
}

#: The record of a run folder's refined model (``RUN/poses/refine.json``).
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


def write_record(out: Path, source: dict, report: RefineReport | None, in_use: bool,
                 mode: str, outcome: str = "refined") -> None:
    """``OUT/refine.json``: the fingerprint of the model, the mode of the decision, its
    outcome (``refined``; ``not explained`` when auto found the refinement did not explain the
    errors; ``well posed``; ``off``), the report (None when nothing was refined) and whether
    the run folder's depth maps use the refined model."""
    from aacvp_cli.io.atomic import atomic_write_text

    record = {"source": source, "mode": mode, "outcome": outcome, "in_use": in_use,
              "report": None if report is None else asdict(report)}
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


def _set_in_use(out: Path, record: dict | None, in_use: bool) -> None:
    if record is not None and bool(record.get("in_use")) != in_use:
        write_record(out, record["source"], _report(record), in_use, record.get("mode", "on"),
                     record.get("outcome", "refined"))


def poorly_posed(model_dir: Path) -> tuple[set[int], int]:
    """``(ids, registered)``: the images whose own observations reproject at ``REFINE_FROM``
    px or more (mean), and how many images have a pose."""
    errors = image_errors(read_reconstruction(model_dir))
    return _poorly(errors), len(errors)


def _poorly(errors: dict[int, float]) -> set[int]:
    return {i for i, e in errors.items() if e >= REFINE_FROM}


def _explained(before: dict[int, float], target: Path, images: set[int] | None,
               report: RefineReport) -> set[int] | None | bool:
    """What of ``--refine-poses auto``'s refinement to keep: True (all of it), False
    (nothing), or the image ids (fewer than ``images``) whose refined pose at least
    ``EXPLAINED``-folds their error. Refining every pose is kept when the mean error fell so."""
    if images is None:
        return report.error_after <= EXPLAINED * report.error_before
    after = image_errors(read_reconstruction(target))
    kept = {i for i in images if after[i] <= EXPLAINED * before[i]}
    return True if kept == images else (kept or False)


def choose_poses(model_dir: Path, image_dir: Path, run_dir: Path, mode: str) -> PoseChoice:
    """Decide which poses a run uses and refine them into ``RUN/refined`` when it is asked
    (``mode`` ``on``: every pose) or when images reproject their own points at
    ``REFINE_FROM`` px or more (``auto``): every pose when they are half the images or more
    (the whole model is off, as SLAM poses are), else only theirs, with the others held fixed
    (a block registered badly; the others keep the frame). ``auto`` keeps a refined pose only
    where it explains the error: where it cuts the image's error to ``EXPLAINED`` of what it
    was or less (every pose: the mean error); where it does not, the error is not the pose's
    (calibration, matches) and moving the camera trades it for another one.

    The outcome is reused while the model is the same (fingerprint of the model files and
    image folder) and the mode too. The record says whether the refined model is in use, so
    that ``fuse``, ``depth``, ``adapt`` and ``eval sparse`` on the run folder follow the same
    choice (:func:`recorded_poses`).
    """
    from aacvp_cli.scene.undistort import model_fingerprint

    if mode not in POSE_MODES:
        raise InputError(f"--refine-poses {mode}: choose one of {', '.join(POSE_MODES)}.")
    out = refined_dir(run_dir)
    target = out / "sparse" / "0"
    record = _read_record(out)
    own = Path(model_dir)
    source = model_fingerprint(model_dir, image_dir)
    if record is not None and record["source"] == source and record.get("mode") == mode:
        report, outcome = _report(record), record.get("outcome")
        if outcome in KEPT_REASONS or (outcome == "not explained" and report is not None):
            _set_in_use(out, record, False)
            return PoseChoice(own, False, KEPT_REASONS.get(outcome) or _unexplained(report))
        if report is not None and target.is_dir():
            _set_in_use(out, record, True)
            return _refined(out, report, report.images)
    if mode == "off":
        if record is None:
            write_record(out, source, None, False, mode, "off")
        _set_in_use(out, record, False)  # a refined model there stays for a later auto run
        return PoseChoice(own, False, KEPT_REASONS["off"])
    before = image_errors(read_reconstruction(model_dir))  # once: the choice and the check
    poorly, registered = _poorly(before), len(before)
    if mode == "auto" and not poorly:
        write_record(out, source, None, False, mode, "well posed")
        return PoseChoice(own, False, KEPT_REASONS["well posed"])
    images = None if mode == "on" or 2 * len(poorly) >= registered else poorly
    log.info("Bundle-adjusting %s of the %d poses of %s into %s.",
             "all" if images is None else len(images), registered, model_dir, out)
    report = refine_model(model_dir, target, images)
    keep = True if mode == "on" else _explained(before, target, images, report)
    if keep is False:
        shutil.rmtree(target, ignore_errors=True)
        write_record(out, source, report, False, mode, "not explained")
        return PoseChoice(own, False, _unexplained(report))
    if keep is not True:  # only some of them: refine those alone, from the project's poses
        report = refine_model(model_dir, target, keep)
    write_record(out, source, report, True, mode)
    return _refined(out, report, registered)


def has_record(run_dir: Path) -> bool:
    """Whether a run folder has decided its poses (a readable ``RUN/poses/refine.json``)."""
    return _read_record(refined_dir(run_dir)) is not None


def _unexplained(report: RefineReport) -> str:
    return (f"the project's own: bundle adjustment did not explain their reprojection error "
            f"(at best {report.error_before:.2f} -> {report.error_after:.2f} px; a pose that "
            f"is the cause falls to {EXPLAINED:g} of it or less), so it is not a pose's.")


def _refined(out: Path, report: RefineReport, registered: int) -> PoseChoice:
    count = report.refined_images if report.refined_images is not None else registered
    scope = ("every pose" if count >= registered else
             f"the {count} of {registered} poses that reprojected at {REFINE_FROM:g} px or "
             "more (the others held fixed)")
    return PoseChoice(out / "sparse" / "0", True,
                      f"bundle-adjusted {scope} into {out}: the sparse points reproject at "
                      f"{report.error_after:.2f} px instead of {report.error_before:.2f}; "
                      f"the cameras moved a median {report.moved_median:.3g} (at most "
                      f"{report.moved_max:.3g}, {report.moved_max / max(report.extent, 1e-12):.1%} "
                      "of their extent).", report)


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
