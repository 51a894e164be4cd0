"""``aacvp reconstruct --refine-poses``: poorly reprojecting poses are bundle-adjusted into the
run folder, run.json says so, the configuration hash tells the two sets of poses apart and
``fuse`` / ``eval sparse`` on the run folder use the same poses (random-init weights, small
size: behaviour, not accuracy)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aacvp_cli.io.pfm import read_pfm
from aacvp_cli.scene import colmap
from tests.cli.helpers import assert_input_error, run
from tests.colmap_projects import turned_project

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "synthetic_room"
FAST = ["--max-size", "96", "--threads", "1", "--device", "cpu", "--refs", "0000.jpg,0001.jpg"]


@pytest.fixture
def turned(tmp_path) -> Path:
    return turned_project(tmp_path / "project", SAMPLE, pixels=2.0)


def _record(project: Path) -> dict:
    return json.loads((project / "aacvp" / "run.json").read_text())


def test_turned_poses_are_refined_recorded_and_followed(turned, weights, monkeypatch):
    result = run("reconstruct", turned, "--weights", weights, "--no-fuse", *FAST)
    assert result.exit_code == 0, result.output
    assert "refined poses" in result.output
    refined = turned / "aacvp" / "poses" / "sparse" / "0"
    record = _record(turned)
    assert record["poses"]["refined"] is True
    assert record["poses"]["model"] == str(refined)
    assert record["poses"]["report"]["error_after"] < record["poses"]["report"]["error_before"]
    refined_hash = record["config_hash"]

    opened = []
    original = colmap.load_scene
    monkeypatch.setattr(colmap, "load_scene",
                        lambda project, *a, **k: opened.append(Path(project))
                        or original(project, *a, **k))
    fused = run("fuse", turned, "--min-conf", "0")  # random weights: low confidence
    assert fused.exit_code == 0, fused.output
    assert opened == [refined]
    monkeypatch.setattr(colmap, "load_scene", original)

    report = run("eval", "sparse", turned, "--json", "--skip-missing")
    assert report.exit_code == 0, report.output
    assert json.loads(report.stdout)["model"] == str(refined)

    again = run("reconstruct", turned, "--weights", weights, "--no-fuse", *FAST)
    assert again.exit_code == 0 and "2 skipped" in again.stderr  # same poses: resumed

    off = run("reconstruct", turned, "--weights", weights, "--no-fuse", "--refine-poses", "off",
              *FAST)
    assert off.exit_code == 0, off.output
    assert "2 done" in off.stderr  # other poses: the maps are made again
    assert _record(turned)["poses"]["refined"] is False
    assert _record(turned)["config_hash"] != refined_hash


def test_well_posed_projects_keep_their_poses(tmp_path, weights):
    project = turned_project(tmp_path / "project", SAMPLE, pixels=0.0)
    result = run("reconstruct", project, "--weights", weights, "--no-fuse", *FAST)
    assert result.exit_code == 0, result.output
    assert _record(project)["poses"]["refined"] is False
    assert not (project / "aacvp" / "poses" / "sparse").exists()


def test_depth_refines_in_a_new_run_folder_and_follows_an_existing_one(turned, weights):
    one = ["--max-size", "96", "--threads", "1", "--device", "cpu", "--weights", weights]
    result = run("depth", turned, "--ref", "0000.jpg", *one)
    assert result.exit_code == 0, result.output
    assert "refined poses" in result.output and _record(turned)["poses"]["refined"] is True
    other = turned / "aacvp_off"
    result = run("reconstruct", turned, "--out", other, "--no-fuse", "--refine-poses", "off",
                 *FAST, "--weights", weights)
    assert result.exit_code == 0, result.output
    result = run("depth", turned, "--out", other, "--ref", "0002.jpg", *one)
    assert result.exit_code == 0, result.output
    record = json.loads((other / "run.json").read_text())
    assert record["poses"]["refined"] is False  # the run folder's choice, not auto


def test_an_unknown_refine_poses_value_is_one_sentence(turned, weights):
    assert_input_error(run("reconstruct", turned, "--weights", weights, "--refine-poses",
                           "sometimes", *FAST), "--refine-poses")


def test_a_reference_whose_pose_pulls_keeps_the_network_depth(tmp_path, weights):
    """The photometric refinement trusts the poses: with ``--refine-poses off`` a turned
    camera (image id 2) gets the network's depth (only scored, for its confidence), the
    others the refined one."""
    project = turned_project(tmp_path / "project", SAMPLE, pixels=4.0, images=[2])
    result = run("reconstruct", project, "--weights", weights, "--no-fuse",
                 "--refine-poses", "off", *FAST)
    assert result.exit_code == 0, result.output
    done = _record(project)["references"]
    assert done["0001.jpg"]["photometric_skipped_px"] >= 1.0
    assert "photometric_skipped_px" not in done["0000.jpg"]
    network = tmp_path / "network"
    result = run("reconstruct", project, "--out", network, "--weights", weights, "--no-fuse",
                 "--refine-poses", "off", "--no-photometric", *FAST)
    assert result.exit_code == 0, result.output
    depth = {name: (read_pfm(project / "aacvp" / "depth" / f"{name}.pfm"),
                    read_pfm(network / "depth" / f"{name}.pfm"))
             for name in ("0000.jpg", "0001.jpg")}
    np.testing.assert_array_equal(*depth["0001.jpg"])
    assert not np.array_equal(*depth["0000.jpg"])
    scored = read_pfm(project / "aacvp" / "confidence" / "0001.jpg.pfm")
    assert not np.array_equal(scored, read_pfm(network / "confidence" / "0001.jpg.pfm"))
