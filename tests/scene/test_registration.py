"""Per-image reprojection errors of the sparse model, and fusion leaving misregistered images out.

Synthetic projects whose observations are the exact projections of their points, except one
image whose keypoints are all moved by the same (2.0, 1.5) px: its mean error is exactly 2.5 px.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import shutil

import numpy as np
import pytest

from aacvp_cli.config import FusionConfig
from aacvp_cli.data.synthetic import generate_scene, write_colmap_project
from aacvp_cli.errors import InputError
from aacvp_cli.fusion.fuse import run_fusion
from aacvp_cli.io.colmap_writer import write_sparse_model
from aacvp_cli.scene.colmap import load_scene
from aacvp_cli.scene.registration import error_limit, misregistered, reprojection_errors

SHIFT = np.array([2.0, 1.5])


def observations(scene, moved: int | None = None) -> list[np.ndarray]:
    """Exact projections of every point into its track's views; ``moved`` gets ``SHIFT``."""
    out = []
    for point, views in zip(scene.points, scene.tracks, strict=True):
        cam = scene.cam_from_world[views, :3, :3] @ point + scene.cam_from_world[views, :3, 3]
        uvw = np.einsum("vij,vj->vi", scene.K[views], cam)
        pixels = uvw[:, :2] / uvw[:, 2:]
        pixels[np.asarray(views) == moved] += SHIFT
        out.append(pixels)
    return out


def test_exact_observations_have_no_error_and_a_moved_image_is_named(tmp_path):
    scene = generate_scene(4, num_views=6, size=(160, 120), supersample=1)
    moved = dataclasses.replace(scene, observations=observations(scene, moved=2))
    project = write_colmap_project(moved, tmp_path / "project")
    errors = reprojection_errors(load_scene(project))
    assert errors[2] == pytest.approx(2.5, abs=1e-6)
    assert np.all(np.delete(errors, 2) < 1e-6)
    assert error_limit(errors) == 1.0  # the floor: the median image is exact
    assert misregistered(errors, error_limit(errors)) == [2]
    assert error_limit(np.array([0.4, 0.5, 0.6, np.nan])) == pytest.approx(1.5)
    assert misregistered(np.array([np.nan, 0.2]), 0.1) == [1]


def _move_keypoints(gt, view: int) -> None:
    scene = gt.scene
    width, height = scene.depths.shape[2], scene.depths.shape[1]
    write_sparse_model(gt.project / "sparse" / "0", scene.names, scene.K, scene.cam_from_world,
                       (width, height), scene.points, np.full((len(scene.points), 3), 128),
                       scene.tracks, observations(scene, moved=view))


def test_fusion_leaves_misregistered_images_out(gt, tmp_path, caplog):
    project = shutil.copytree(gt.project, tmp_path / "project")
    run = dataclasses.replace(gt, project=project, out=project / "aacvp")
    _move_keypoints(run, view=3)
    name = gt.scene.names[3]
    config = FusionConfig(preview=False)
    with caplog.at_level(logging.WARNING, logger="aacvp_cli"):
        result = run_fusion(project, run.out, config)
    assert result.misregistered == [name] and name not in result.fused
    assert len(result.fused) == len(gt.scene.names) - 1
    assert any("1 images reproject their sparse points" in r.getMessage()
               and name in r.getMessage() for r in caplog.records)
    kept = run_fusion(project, run.out, dataclasses.replace(config, max_image_error=math.inf))
    assert kept.misregistered == [] and name in kept.fused
    with pytest.raises(InputError, match="Every image to fuse reprojects"):
        run_fusion(project, run.out, config, refs=[name])
    with pytest.raises(InputError, match="--max-image-error must be positive"):
        run_fusion(project, run.out, dataclasses.replace(config, max_image_error=0.0))


def test_views_prints_each_images_error_and_flags_the_moved_one(tmp_path):
    from tests.cli.helpers import run

    scene = generate_scene(4, num_views=6, size=(160, 120), supersample=1)
    moved = dataclasses.replace(scene, observations=observations(scene, moved=2))
    project = write_colmap_project(moved, tmp_path / "project")
    result = run("views", project, "--out", tmp_path / "out")
    assert result.exit_code == 0, result.output
    text = " ".join(result.stdout.split())
    assert f"{scene.names[2]} id 3" in text
    assert "sparse error 2.50 px (above 1 px: misregistered" in text
    assert text.count("misregistered") == 1 and "sparse error 0.00 px" in text
