"""``aacvp refine-poses``: perturbed poses come back near the exact ones, in the same units."""

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from tests.cli.helpers import assert_input_error, run
from tests.colmap_projects import turned_project

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "synthetic_room"


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a[:3, :3] @ b[:3, :3].T) - 1) / 2
    return float(np.arccos(np.clip(cos, -1, 1)))


@pytest.fixture
def perturbed(tmp_path):
    """The sample project with every camera turned by about 2 px (its points kept)."""
    return turned_project(tmp_path / "project", SAMPLE, pixels=2.0)


def test_refined_poses_are_near_the_exact_ones_in_the_same_units(perturbed, tmp_path):
    out = tmp_path / "refined"
    result = run("refine-poses", perturbed, "--out", out)
    assert result.exit_code == 0, result.output
    assert "Next: aacvp reconstruct" in result.output
    assert (out / "images").is_dir()
    exact = pycolmap.Reconstruction(str(SAMPLE / "sparse" / "0"))
    given = pycolmap.Reconstruction(str(perturbed / "sparse" / "0"))
    refined = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    given.update_point_3d_errors()
    refined.update_point_3d_errors()
    assert refined.compute_mean_reprojection_error() < 0.5 * given.compute_mean_reprojection_error()
    centres = np.array([exact.images[i].projection_center() for i in sorted(exact.images)])
    extent = np.ptp(centres, axis=0).max()
    for i in exact.images:
        true = exact.images[i].cam_from_world().matrix()
        assert np.linalg.norm(refined.images[i].projection_center()
                              - exact.images[i].projection_center()) < 0.01 * extent
        assert _angle(refined.images[i].cam_from_world().matrix(), true) < 0.5 * _angle(
            given.images[i].cam_from_world().matrix(), true)


def test_an_existing_refined_model_needs_overwrite(perturbed, tmp_path):
    out = tmp_path / "refined"
    assert run("refine-poses", perturbed, "--out", out).exit_code == 0
    assert_input_error(run("refine-poses", perturbed, "--out", out), "--overwrite")
    assert run("refine-poses", perturbed, "--out", out, "--overwrite").exit_code == 0


def test_a_missing_project_is_one_sentence(tmp_path):
    assert_input_error(run("refine-poses", tmp_path / "nowhere"))
