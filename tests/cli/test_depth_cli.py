"""``aacvp depth`` and ``aacvp reconstruct --no-fuse`` through CliRunner, with the error paths.

A copy of ``sample_data/synthetic_room`` and a random-init checkpoint (the ``project`` and
``weights`` fixtures of ``tests/conftest.py``), at ``--max-size 96``.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest
import torch

from aacvp_cli.config import DepthConfig
from tests.cli.helpers import assert_input_error, run
from tests.inference.helpers import interrupt_second_reference

FAST = ["--max-size", "96", "--threads", "1", "--device", "cpu"]


def test_depth_from_inside_the_project_by_id_and_by_name(project, weights, monkeypatch):
    monkeypatch.chdir(project)
    result = run("depth", "--ref", "3", "--weights", weights, *FAST)
    assert result.exit_code == 0, result.output
    assert (project / "aacvp" / "depth" / "0002.jpg.pfm").is_file()
    assert "1 done" in result.stderr and "s/view" in result.stderr
    result = run("depth", "--ref", "0004.jpg", "--weights", weights, *FAST)
    assert result.exit_code == 0, result.output
    views = json.loads((project / "aacvp" / "views.json").read_text())
    names = [r["name"] for r in views["references"]]
    assert names == ["0002.jpg", "0004.jpg"] and "processed" in views["references"][0]


def test_planes_reach_the_depth_search_and_the_config_record(project, weights):
    result = run("depth", project, "--ref", "1", "--weights", weights, "--planes", "16,4", *FAST)
    assert result.exit_code == 0, result.output
    record = json.loads((project / "aacvp" / "run.json").read_text())
    depth = record["config"]["depth"]
    assert (depth["coarse_planes"], depth["residual_planes"]) == (16, 4)


def test_the_plane_search_options_reach_the_depth_search_and_the_record(
        project, weights):
    result = run("depth", project, "--ref", "1", "--weights", weights, "--refine", "1",
                 "--pixel-interval", "0.5", "--coarse-window", "2", "--far-planes", "1.5",
                 "--plane-motion", "1.5", *FAST)
    assert result.exit_code == 0, result.output
    depth = json.loads((project / "aacvp" / "run.json").read_text())["config"]["depth"]
    assert (depth["refine_passes"], depth["pixel_interval"]) == (1, 0.5)
    assert (depth["coarse_window"], depth["far_planes"]) == (2, 1.5)
    assert (depth["plane_motion"], depth["max_coarse_planes"]) == (1.5, 192)


def test_the_photometric_refinement_reaches_the_depth_and_remakes_the_maps(project, weights):
    args = ["depth", project, "--ref", "1", "--weights", weights, *FAST]
    assert run(*args, "--no-photometric").exit_code == 0
    plain = (project / "aacvp" / "depth" / "0000.jpg.pfm").read_bytes()
    record = json.loads((project / "aacvp" / "run.json").read_text())["config"]["depth"]
    assert record["photometric"] is False
    off = dataclasses.replace(DepthConfig(), photometric=False).to_dict()
    assert "photometric" not in off  # the hash of the runs made before it existed
    result = run(*args)  # photometric by default
    assert result.exit_code == 0, result.output
    assert "1 done" in result.stderr  # a new configuration: remade, not skipped
    record = json.loads((project / "aacvp" / "run.json").read_text())["config"]["depth"]
    assert record["photometric"] is True
    done = json.loads((project / "aacvp" / "run.json").read_text())["references"]["0000.jpg"]
    assert done["photometric_seconds"] > 0
    assert (project / "aacvp" / "depth" / "0000.jpg.pfm").read_bytes() != plain


def test_reconstruct_reports_a_corrupt_image_and_finishes_the_others(project, weights):
    (project / "images" / "0001.jpg").write_bytes(b"\xff\xd8garbage")
    result = run("reconstruct", project, "--refs", "1,2", "--refs", "3", "--no-fuse",
                 "--weights", weights, *FAST)
    assert result.exit_code == 1, result.output
    assert "2 done" in result.stderr and "1 failed" in result.stderr
    assert "0001.jpg" in result.stderr and "corrupt" in result.stderr
    for name in ("0000.jpg", "0002.jpg"):
        assert (project / "aacvp" / "depth" / f"{name}.pfm").is_file()
    again = run("reconstruct", project, "--refs", "1,2,3", "--no-fuse", "--weights", weights,
                *FAST)
    assert again.exit_code == 1 and "2 skipped" in again.stderr


def test_depth_of_an_unreadable_reference_is_an_input_error(project, weights):
    (project / "images" / "0001.jpg").write_bytes(b"")
    result = run("depth", project, "--ref", "0001.jpg", "--weights", weights, *FAST)
    assert_input_error(result, "0001.jpg")


def test_every_image_unreadable_is_one_input_error(project, weights):
    for image in (project / "images").iterdir():
        image.write_bytes(b"broken")
    assert_input_error(run("reconstruct", project, "--no-fuse", "--weights", weights, *FAST),
                       "Cannot")


def test_interrupt_exits_130_and_keeps_what_was_finished(project, weights, monkeypatch):
    calls = interrupt_second_reference(monkeypatch)
    result = run("reconstruct", project, "--refs", "1,2,3", "--no-fuse", "--weights", weights,
                 *FAST)
    assert result.exit_code == 130 and "rerun to resume" in result.stderr
    assert (project / "aacvp" / "depth" / f"{calls[0]}.pfm").is_file()


@pytest.mark.parametrize("args,fragments", [
    (["--device", "gpu"], ["--device"]),
    (["--preset", "turbo"], ["--preset", "fast"]),
    (["--levels", "many"], ["--levels"]),
    (["--tile", "big"], ["--tile"]),
    (["--tile", "4"], ["--tile"]),
    (["--max-size", "8"], ["--max-size"]),
    (["--max-memory", "0"], ["--max-memory"]),
    (["--num-src", "0"], ["--num-src"]),
    (["--levels", "-1"], ["--levels"]),
    (["--threads", "0"], ["--threads"]),
    (["--precision", "fp8"], ["precision"]),
    (["--depth-range", "5", "1"], ["--depth-range"]),
    (["--planes", "48"], ["--planes", "COARSE,RESIDUAL"]),
    (["--planes", "48,1"], ["--planes"]),
    (["--refine", "-1"], ["--refine"]),
    (["--pixel-interval", "0"], ["--pixel-interval"]),
    (["--coarse-window", "-1"], ["--coarse-window"]),
    (["--far-planes", "-1"], ["--far-planes"]),
    (["--plane-motion", "65"], ["--plane-motion"]),
    (["--ref", "nosuch.jpg"], ["nosuch.jpg", "registered"]),
    (["--ref", "0000.jpeg"], ["did you mean 0000.jpg"]),
])
def test_bad_options_are_one_line_input_errors(project, weights, args, fragments):
    if "--ref" not in args:
        args = [*args, "--ref", "1"]
    assert_input_error(run("depth", project, "--weights", weights, *FAST[:4], *args),
                       *fragments)


def test_missing_project_weights_and_ref(project, tmp_path, weights, monkeypatch):
    assert_input_error(run("reconstruct", tmp_path / "nope", "--weights", weights),
                       "does not exist")
    assert_input_error(run("depth", project, "--ref", "1", "--weights", tmp_path / "w.pt"),
                       "w.pt", "--weights")
    monkeypatch.setattr("aacvp_cli.pipeline.default_weights", lambda: tmp_path / "shipped.pt")
    assert_input_error(run("reconstruct", project), "shipped", "--weights")
    assert_input_error(run("depth", project, "--weights", weights), "--ref")
    assert_input_error(run("depth", project, "--ref", "1", "--weights", project / "images"
                           / "0000.jpg"), "Cannot read the weights")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_cuda_without_a_gpu_is_an_input_error(project, weights):
    assert_input_error(run("depth", project, "--ref", "1", "--weights", weights, "--device",
                           "cuda"), "CUDA", "--device cpu")


def test_help_does_not_import_torch():
    code = ("import sys, aacvp_cli.cli.app as a; from typer.testing import CliRunner; "
            "r = CliRunner().invoke(a.app, ['reconstruct', '--help']); "
            "assert r.exit_code == 0 and '--max-size' in r.output; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
