"""``aacvp fuse``, ``aacvp mesh`` and ``aacvp export colmap`` through CliRunner, with the error
paths of the fusion issue."""

from __future__ import annotations

import shutil

import numpy as np

from aacvp_cli.io.ply import read_ply, write_ply
from tests.cli.helpers import assert_input_error, run


def test_fuse_default_output_and_summary(gt, tmp_path):
    project = shutil.copytree(gt.project, tmp_path / "project")
    result = run("fuse", project, "--device", "cpu", "--threads", "1")
    assert result.exit_code == 0, result.output
    cloud = read_ply(project / "aacvp" / "scene.ply")
    assert f"{len(cloud):,} points from 6 images, bbox (" in result.stderr
    assert (project / "aacvp" / "preview" / "scene.png").is_file()
    assert (project / "aacvp" / "masks" / "0000.png.png").is_file()


def test_fuse_out_run_voxel_and_mesh(gt, tmp_path):
    out = tmp_path / "cloud.ply"
    result = run("fuse", gt.project, "--run", gt.out, "--ply", out, "--voxel", 0.02,
                 "--no-preview", "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert out.is_file() and not (gt.out / "preview" / "cloud.png").exists()
    result = run("mesh", out, "--depth", 6)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "cloud_mesh.ply").is_file() and "triangles" in result.stderr


def test_fuse_errors(gt, tmp_path):
    assert_input_error(run("fuse", gt.project, "--ply", tmp_path / "missing" / "scene.ply"),
                       "does not exist", "--ply")
    assert_input_error(run("fuse", gt.project, "--ply", tmp_path / "scene.txt"), ".ply")
    assert_input_error(run("fuse", gt.project, "--run", tmp_path), "No depth/ folder",
                       "--run DIR")
    assert_input_error(run("fuse", gt.project, "--ply", tmp_path / "a.ply", "--min-conf", 3),
                       "--min-conf 3 removed every pixel", "try --min-conf")
    assert_input_error(run("fuse", gt.project, "--ply", tmp_path / "a.ply", "--max-depth-diff",
                           1e-9), "--max-depth-diff", "try")
    assert_input_error(run("fuse", gt.project, "--mask-dir", tmp_path / "nothing"),
                       "--mask-dir")
    assert_input_error(run("fuse", gt.project, "--device", "tpu"), "--device")
    assert_input_error(run("fuse", gt.project, "--min-texture", -1), "--min-texture")
    assert_input_error(run("fuse", gt.project, "--ply", tmp_path / "a.ply", "--min-texture",
                           1e4), "--min-texture 10000 removed every pixel", "--min-texture 0")
    assert_input_error(run("fuse", gt.project, "--max-color-diff", 0), "--max-color-diff")
    assert not (tmp_path / "a.ply").exists()


def test_fuse_photometric_check_drops_points(gt, tmp_path):
    project = shutil.copytree(gt.project, tmp_path / "project")
    plain = run("fuse", project, "--ply", tmp_path / "plain.ply", "--min-texture", 0)
    checked = run("fuse", project, "--ply", tmp_path / "checked.ply", "--max-color-diff", 5)
    assert plain.exit_code == checked.exit_code == 0, plain.output + checked.output
    assert 0 < len(read_ply(tmp_path / "checked.ply")) < len(read_ply(tmp_path / "plain.ply"))


def test_fuse_size_mismatch_is_an_input_error(gt, tmp_path):
    project = shutil.copytree(gt.project, tmp_path / "project")
    from aacvp_cli.io.pfm import write_pfm

    write_pfm(project / "aacvp" / "depth" / "0003.png.pfm", np.ones((10, 10), np.float32))
    assert_input_error(run("fuse", project), "0003.png.pfm is 10x10", "160x120")


def test_mesh_errors(tmp_path):
    assert_input_error(run("mesh", tmp_path / "none.ply"), "does not exist")
    cloud = tmp_path / "c.ply"
    write_ply(cloud, np.zeros((5, 3)))
    assert_input_error(run("mesh", cloud, "--ply", tmp_path / "no" / "m.ply"), "does not exist")
    assert_input_error(run("mesh", cloud, "--ply", cloud), "overwrite")
    assert_input_error(run("mesh", cloud), "at least 100")


def test_export_colmap(gt, tmp_path):
    result = run("export", "colmap", gt.project, "--out", tmp_path / "ws")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "ws" / "stereo" / "depth_maps" / "0000.png.geometric.bin").is_file()
    assert (tmp_path / "ws" / "sparse" / "cameras.bin").is_file()
    assert_input_error(run("export", "colmap", gt.project, "--run", tmp_path / "ws",
                           "--out", tmp_path / "ws2"), "No depth maps")


def test_old_option_spellings_still_work(gt, tmp_path):
    """fuse's --work (the run folder, now --run) with a deprecation line; --out, the cloud's
    alias of --ply, silently."""
    out = tmp_path / "old.ply"
    result = run("fuse", gt.project, "--work", gt.out, "--out", out, "--no-preview")
    assert result.exit_code == 0, result.output
    assert out.is_file()
    assert "--work is now --run" in result.stderr and "--out" not in result.stderr
    assert_input_error(run("fuse", gt.project, "--run", gt.out, "--work", gt.out),
                       "Pass --run only")
