"""``aacvp eval depth | cloud | sparse`` through CliRunner, with the bad-input cases."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from aacvp_cli.data.synthetic import generate_scene, write_colmap_project
from aacvp_cli.io.pfm import write_pfm
from aacvp_cli.io.ply import write_ply
from tests.cli.helpers import assert_input_error, run


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A small synthetic project with png16 ground truth and a run holding 1.5 x the truth."""
    root = tmp_path_factory.mktemp("eval")
    scene = generate_scene(3, num_views=3, size=(48, 32))
    write_colmap_project(scene, root / "proj", depth_format="png16")
    for name, depth in zip(scene.names[:2], scene.depths[:2], strict=True):
        write_pfm(root / "run" / "depth" / f"{name}.pfm", depth * 1.5)
    return root


def test_eval_depth_table_and_json(synthetic):
    result = run("eval", "depth", synthetic / "run", synthetic / "proj" / "gt_depth")
    assert result.exit_code == 0, result.output
    assert "overall" in result.stdout and "counted against completeness" in result.stdout
    result = run("eval", "depth", synthetic / "run", synthetic / "proj", "--json",
                 "--thresholds", "0.5")
    data = json.loads(result.stdout)
    assert data["overall"]["abs_rel"] == pytest.approx(0.5, abs=1e-3)
    assert data["overall"]["completeness"] == pytest.approx(2 / 3, abs=0.05)
    assert data["missing"] == ["0002.png"] and data["thresholds_m"] == [0.5]
    assert data["images"][2]["abs_rel"] is None  # NaN becomes null


def test_eval_sparse_runs(synthetic):
    result = run("eval", "sparse", synthetic / "proj", synthetic / "run", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["flagged"] == ["0002.png"] and data["overall"]["within_1pct"] == 0.0
    assert data["overall"]["within_5pct"] == 0.0  # 50% too far everywhere
    table = run("eval", "sparse", synthetic / "proj", synthetic / "run")
    assert table.exit_code == 0 and "no depth map" in table.stdout


def test_eval_sparse_min_conf_keeps_only_the_confident_depth(synthetic, tmp_path):
    """Exact depth on the left half (confidence 0.9), 1.5 x the truth on the right (0.1): with
    --min-conf 0.5 only the left counts: coverage falls to its share, no point within 1 % is
    lost (the right half had none) and the median error falls."""
    scene = generate_scene(3, num_views=3, size=(48, 32))
    run_dir = tmp_path / "run"
    for name, depth in zip(scene.names, scene.depths, strict=True):
        left = np.arange(depth.shape[1])[None, :] < depth.shape[1] // 2
        write_pfm(run_dir / "depth" / f"{name}.pfm", np.where(left, depth, 1.5 * depth))
        write_pfm(run_dir / "confidence" / f"{name}.pfm",
                  np.where(left, 0.9, 0.1).astype(np.float32) * np.ones_like(depth))
    project = synthetic / "proj"
    every = json.loads(run("eval", "sparse", project, run_dir, "--json").stdout)["overall"]
    result = run("eval", "sparse", project, run_dir, "--json", "--min-conf", "0.5")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    kept = data["overall"]
    assert data["min_conf"] == 0.5 and every["coverage"] == pytest.approx(1.0)
    assert 0.2 < kept["coverage"] < 0.8
    assert kept["within_1pct"] == pytest.approx(every["within_1pct"])
    assert kept["within_1pct"] > 0.2 and kept["median_rel"] < every["median_rel"] / 2
    assert_input_error(run("eval", "sparse", project, synthetic / "run", "--min-conf", "0.5"),
                       "confidence")


def test_eval_cloud_with_plot(tmp_path):
    ref = np.random.default_rng(0).uniform(0, 1, (5000, 3))
    write_ply(tmp_path / "ref.ply", ref)
    write_ply(tmp_path / "pred.ply", ref + [0.001, 0, 0])
    result = run("eval", "cloud", tmp_path / "pred.ply", tmp_path / "ref.ply", "--threshold",
                 "0.002", "--plot", tmp_path / "plots", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["f_score"] == 1.0 and data["accuracy_mean"] == pytest.approx(0.001, abs=1e-6)
    assert (tmp_path / "plots" / "histogram.png").is_file()
    assert (tmp_path / "plots" / "error.png").is_file()
    table = run("eval", "cloud", tmp_path / "pred.ply", tmp_path / "ref.ply")
    assert table.exit_code == 0 and "F-score" in table.stdout and "auto" in table.stdout


def test_error_paths(synthetic, tmp_path):
    assert_input_error(run("eval", "depth", tmp_path / "nope", synthetic / "proj"),
                       "does not exist")
    assert_input_error(run("eval", "depth", synthetic / "run", tmp_path / "nope"),
                       "does not exist")
    (tmp_path / "empty").mkdir()
    assert_input_error(run("eval", "depth", tmp_path / "empty", synthetic / "proj"),
                       "No depth maps")
    assert_input_error(run("eval", "depth", synthetic / "run", synthetic / "proj",
                           "--thresholds", "x"), "--thresholds")
    assert_input_error(run("eval", "depth", synthetic / "run", synthetic / "proj",
                           "--min-conf", "0.5"), "confidence")
    assert_input_error(run("eval", "sparse", synthetic / "proj", tmp_path / "norun"),
                       "No run folder")
    assert_input_error(run("eval", "sparse", tmp_path / "nope"), "does not exist")
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    write_ply(tmp_path / "ref.ply", np.eye(3))
    assert_input_error(run("eval", "cloud", tmp_path / "empty.ply", tmp_path / "ref.ply"),
                       "no points")
    assert_input_error(run("eval", "cloud", tmp_path / "ref.ply", tmp_path / "missing.ply"),
                       "does not exist")
    assert_input_error(run("eval", "cloud", tmp_path / "ref.ply", tmp_path / "ref.ply",
                           "--bbox", 1, 1, 1, 0, 0, 0), "--bbox")
    assert_input_error(run("eval", "cloud", tmp_path / "ref.ply", tmp_path / "ref.ply",
                           "--threshold", "-1"), "--threshold")


def test_eval_cloud_plot_through_a_registered_camera(synthetic, tmp_path):
    ref = np.random.default_rng(1).uniform(-1, 1, (2000, 3)) + [0, 0, 4]
    write_ply(tmp_path / "ref.ply", ref)
    result = run("eval", "cloud", tmp_path / "ref.ply", tmp_path / "ref.ply", "--plot",
                 tmp_path / "plots", "--plot-camera", "0001.png", "--project",
                 synthetic / "proj")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "plots" / "error.png").is_file() and "Plots:" in result.stdout
    assert_input_error(run("eval", "cloud", tmp_path / "ref.ply", tmp_path / "ref.ply",
                           "--plot", tmp_path / "plots", "--plot-camera", "nope.png",
                           "--project", synthetic / "proj"), "nope.png", "registered")

def test_importing_the_module_stays_cheap():
    code = ("import sys, aacvp_cli.cli.eval; "
            "print(any(m.split('.')[0] in ('torch', 'open3d', 'numpy') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
