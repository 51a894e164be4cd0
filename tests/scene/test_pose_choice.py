"""Which poses a run uses (``scene.refine.choose_poses`` / ``recorded_poses``): refined into
the run folder when they reproject poorly, reused, followed by later steps, never silently
taken from another model."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from aacvp_cli.errors import InputError
from aacvp_cli.scene.refine import (
    REFINE_FROM,
    choose_poses,
    image_errors,
    poorly_posed,
    posed_project,
    recorded_poses,
    refined_dir,
    reprojection_error,
)
from tests.colmap_projects import jitter_keypoints, turned_project

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "synthetic_room"


@pytest.fixture
def turned(tmp_path) -> Path:
    """The sample project with every camera turned by about 2 px."""
    return turned_project(tmp_path / "project", SAMPLE, pixels=2.0)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a[:3, :3] @ b[:3, :3].T) - 1) / 2
    return float(np.arccos(np.clip(cos, -1, 1)))


def _paths(project: Path) -> tuple[Path, Path]:
    return project / "sparse" / "0", project / "images"


def test_auto_refines_poses_that_reproject_poorly_and_reuses_the_result(turned, tmp_path):
    model, images = _paths(turned)
    run = tmp_path / "run"
    assert reprojection_error(model) >= REFINE_FROM
    choice = choose_poses(model, images, run, "auto")
    assert choice.refined and choice.model_dir == refined_dir(run) / "sparse" / "0"
    assert choice.report.error_after < 0.5 * choice.report.error_before
    assert reprojection_error(choice.model_dir) == pytest.approx(choice.report.error_after)
    record = json.loads((refined_dir(run) / "refine.json").read_text())
    assert record["in_use"] is True
    written = (choice.model_dir / "images.bin").stat().st_mtime_ns
    again = choose_poses(model, images, run, "auto")
    assert again.report == choice.report
    assert (choice.model_dir / "images.bin").stat().st_mtime_ns == written  # not redone


def test_auto_refines_only_a_few_poorly_posed_images_against_the_others(tmp_path):
    project = turned_project(tmp_path / "project", SAMPLE, pixels=3.0, images=[2, 3])
    model, images = _paths(project)
    assert poorly_posed(model) == ({2, 3}, 12)
    choice = choose_poses(model, images, tmp_path / "run", "auto")
    assert choice.refined and choice.report.refined_images == 2
    exact = pycolmap.Reconstruction(str(SAMPLE / "sparse" / "0"))
    given = pycolmap.Reconstruction(str(model))
    refined = pycolmap.Reconstruction(str(choice.model_dir))
    for image_id in exact.images:
        true = exact.images[image_id].cam_from_world().matrix()
        after = refined.images[image_id].cam_from_world().matrix()
        if image_id in (2, 3):
            before = given.images[image_id].cam_from_world().matrix()
            assert _angle(after, true) < 0.2 * _angle(before, true)
        else:
            assert np.allclose(after, true, atol=1e-12)  # held fixed: frame and units kept
    assert max(image_errors(refined).values()) < REFINE_FROM


def test_auto_keeps_only_the_refined_poses_that_explain_their_error(tmp_path):
    project = turned_project(tmp_path / "project", SAMPLE, pixels=3.0, images=[2, 3])
    jitter_keypoints(project, [7], pixels=2.0)  # its error is its matches', not its pose's
    model, images = _paths(project)
    assert poorly_posed(model)[0] == {2, 3, 7}
    choice = choose_poses(model, images, tmp_path / "run", "auto")
    assert choice.refined and choice.report.refined_images == 2
    given = pycolmap.Reconstruction(str(model))
    refined = pycolmap.Reconstruction(str(choice.model_dir))
    assert np.allclose(refined.images[7].cam_from_world().matrix(),
                       given.images[7].cam_from_world().matrix(), atol=1e-12)


def test_auto_keeps_the_project_poses_when_refining_explains_nothing(tmp_path, caplog):
    project = turned_project(tmp_path / "project", SAMPLE, pixels=0.0)
    jitter_keypoints(project, [2, 3], pixels=2.0)
    model, images = _paths(project)
    run = tmp_path / "run"
    assert poorly_posed(model)[0] == {2, 3}
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        choice = choose_poses(model, images, run, "auto")
    assert "Bundle-adjusting" in caplog.text  # the check can see a bundle adjustment
    assert not choice.refined and choice.model_dir == model and "did not explain" in choice.reason
    record = json.loads((refined_dir(run) / "refine.json").read_text())
    assert record["outcome"] == "not explained" and record["in_use"] is False
    assert not (refined_dir(run) / "sparse" / "0").exists()
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        again = choose_poses(model, images, run, "auto")
    assert not again.refined and "Bundle-adjusting" not in caplog.text  # the verdict is kept
    assert not recorded_poses(model, images, run).refined


def test_auto_keeps_poses_that_reproject_well(tmp_path):
    model, images = _paths(SAMPLE)
    run = tmp_path / "run"
    assert reprojection_error(model) < REFINE_FROM
    choice = choose_poses(model, images, run, "auto")
    assert not choice.refined and choice.model_dir == model and choice.report is None
    assert "no image reprojects" in choice.reason
    record = json.loads((refined_dir(run) / "refine.json").read_text())
    assert record["outcome"] == "well posed" and not record["in_use"]  # decided once
    assert not (refined_dir(run) / "sparse").exists()


def test_on_refines_anyway_and_off_hands_the_run_back_to_the_project(tmp_path):
    model, images = _paths(SAMPLE)
    run = tmp_path / "run"
    assert choose_poses(model, images, run, "on").refined
    assert recorded_poses(model, images, run).refined
    off = choose_poses(model, images, run, "off")
    assert not off.refined and off.model_dir == model
    assert not recorded_poses(model, images, run).refined
    assert json.loads((refined_dir(run) / "refine.json").read_text())["in_use"] is False
    assert choose_poses(model, images, run, "on").refined  # the refined model comes back


def test_later_steps_follow_the_record_but_never_a_refined_model_of_other_poses(
        turned, tmp_path, caplog):
    model, images = _paths(turned)
    run = tmp_path / "run"
    assert not recorded_poses(model, images, run).refined  # nothing refined yet
    choose_poses(model, images, run, "auto")
    project, project_images, choice = posed_project(turned, None, run)
    assert choice.refined and project == refined_dir(run) / "sparse" / "0"
    assert project_images == images
    turned_project(turned, SAMPLE, pixels=2.0, seed=1)  # the user's model changed since
    with caplog.at_level(logging.WARNING):
        choice = recorded_poses(model, images, run)
    assert not choice.refined and "another model" in caplog.text


def test_an_unknown_mode_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="auto, on, off"):
        choose_poses(*_paths(SAMPLE), tmp_path / "run", "maybe")


def test_the_refined_model_keeps_every_image_and_point(turned, tmp_path):
    model, images = _paths(turned)
    choice = choose_poses(model, images, tmp_path / "run", "on")
    given, refined = pycolmap.Reconstruction(str(model)), pycolmap.Reconstruction(
        str(choice.model_dir))
    assert sorted(refined.images) == sorted(given.images)
    assert refined.num_points3D() == given.num_points3D()
