"""``aacvp views`` and ``aacvp export mvsnet`` through CliRunner, with every bad-input case."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aacvp_cli.io.mvsnet import read_cam_txt, read_pair_txt
from aacvp_cli.io.views_json import read_views_json
from tests.cli.helpers import assert_input_error, run
from tests.colmap_projects import make_project, shared_project, synthesize


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("project")
    make_project(root, rec=synthesize(num_views=6, num_points=200))
    return root


def test_views_writes_views_json_and_prints_tables(project, tmp_path):
    result = run("views", project, "--out", tmp_path / "out", "--num-src", 3)
    assert result.exit_code == 0, result.output
    views = read_views_json(tmp_path / "out" / "views.json")
    assert len(views.references) == 6 and views.meta["num_src"] == 3
    first = views.references[0]
    assert first.depth_range[0] < first.depth_range[1]
    # Up to 3 scored sources each; unscored ones only top a reference up to 2.
    counts = [len(r.sources) for r in views.references]
    assert all(2 <= c <= 3 for c in counts), counts
    assert first.name in result.stdout and "shared" in result.stdout


def test_rerun_keeps_the_processed_grid_and_other_extra_data(project, tmp_path):
    out = tmp_path / "out"
    assert run("views", project, "--out", out, "--num-src", 3).exit_code == 0
    path = out / "views.json"
    data = json.loads(path.read_text())
    refs = data["references"]
    for ref in refs:  # what the depth stage adds to each entry
        ref["processed"] = {"width": 32, "height": 24, "scale": 0.5,
                            "K": (np.asarray(ref["K"]) * [[0.5], [0.5], [1]]).tolist()}
        ref["note"] = f"kept {ref['name']}"
    refs[1]["width"] += 2  # as if the image had changed since: its grid is stale
    path.write_text(json.dumps(data))
    result = run("views", project, "--out", out, "--num-src", 2)
    assert result.exit_code == 0, result.output
    views = read_views_json(path)
    assert all(len(r.sources) == 2 for r in views.references) and views.meta["num_src"] == 2
    assert all(r.extra["note"] == f"kept {r.name}" for r in views.references)
    assert "processed" not in views.references[1].extra
    for before, after in zip(refs, views.references, strict=True):
        if after is not views.references[1]:
            assert after.extra["processed"] == before["processed"]


def test_default_output_is_project_aacvp(tmp_path):
    make_project(tmp_path, rec=synthesize(num_views=3, num_points=50))
    assert run("views", tmp_path).exit_code == 0
    assert (tmp_path / "aacvp" / "views.json").is_file()


def test_ref_by_id_or_name_and_json(project, tmp_path):
    views = read_views_json_after(project, tmp_path)
    name, image_id = views.references[2].name, views.references[2].image_id
    for ref in (name, str(image_id)):
        result = run("views", project, "--out", tmp_path / "o", "--ref", ref, "--json")
        assert result.exit_code == 0, result.output
        data = json.loads(result.stdout)
        assert [r["name"] for r in data["references"]] == [name]


def read_views_json_after(project, tmp_path):
    assert run("views", project, "--out", tmp_path / "o").exit_code == 0
    return read_views_json(tmp_path / "o" / "views.json")


def test_depth_range_override(project, tmp_path):
    result = run("views", project, "--out", tmp_path, "--depth-range", 0.5, 9, "--json")
    assert result.exit_code == 0, result.output
    refs = json.loads(result.stdout)["references"]
    assert all(r["depth_range"] == [0.5, 9.0] and r["depth_range_source"] == "override"
               for r in refs)
    assert_input_error(run("views", project, "--out", tmp_path, "--depth-range", 3, 1),
                       "0 < MIN < MAX")


def test_missing_project_path(tmp_path):
    assert_input_error(run("views", tmp_path / "nope"), "does not exist")


def test_folder_without_model(tmp_path):
    (tmp_path / "images").mkdir()
    assert_input_error(run("views", tmp_path), "No COLMAP model found")


def test_model_without_registered_images(tmp_path):
    rec = synthesize(num_views=2, num_points=10)
    for frame_id in list(rec.reg_frame_ids()):
        rec.deregister_frame(frame_id)
    make_project(tmp_path, rec=rec)
    assert_input_error(run("views", tmp_path), "no registered images")


def test_missing_images_are_named(tmp_path):
    rec = synthesize(num_views=3, num_points=20)
    make_project(tmp_path, rec=rec)
    name = sorted(im.name for im in rec.images.values())[0]
    (tmp_path / "images" / name).unlink()
    assert_input_error(run("views", tmp_path), "1 of 3 registered images are missing", name)


def test_corrupt_image(tmp_path):
    rec = synthesize(num_views=3, num_points=20)
    make_project(tmp_path, rec=rec)
    name = sorted(im.name for im in rec.images.values())[1]
    (tmp_path / "images" / name).write_bytes(b"\x89PNG broken")
    assert_input_error(run("views", tmp_path), "Cannot decode the image", name)


def test_image_of_the_wrong_size(tmp_path):
    import cv2

    rec = synthesize(num_views=3, num_points=20)
    make_project(tmp_path, rec=rec)
    name = sorted(im.name for im in rec.images.values())[0]
    cv2.imwrite(str(tmp_path / "images" / name), np.zeros((12, 16, 3), np.uint8))
    assert_input_error(run("views", tmp_path), name, "16x12", "64x48")


def test_empty_points3d_needs_depth_range(tmp_path):
    rec = synthesize(num_views=3, num_points=20)
    rec.delete_all_points2D_and_points3D()
    make_project(tmp_path, rec=rec)
    assert_input_error(run("views", tmp_path), "points3D is empty", "--depth-range")
    result = run("views", tmp_path, "--depth-range", 1, 4)
    assert result.exit_code == 0, result.output


def test_unknown_ref_suggests_close_names(project, tmp_path):
    name = read_views_json_after(project, tmp_path).references[0].name
    typo = name.replace("frame", "frme")
    assert_input_error(run("views", project, "--out", tmp_path / "o", "--ref", typo),
                       "is not a registered image", f"did you mean {name}")
    assert_input_error(run("views", project, "--out", tmp_path / "o", "--ref", "zzz"),
                       "run `aacvp views` to list them")


def test_unwritable_output_folder(project, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    assert_input_error(run("views", project, "--out", blocker / "out"),
                       "Cannot write to the output folder", "--run DIR")


def test_export_mvsnet(project, tmp_path):
    out = tmp_path / "mvs"
    result = run("export", "mvsnet", project, "--out", out, "--run", tmp_path / "w",
                 "--num-src", 2)
    assert result.exit_code == 0, result.output
    pairs = read_pair_txt(out / "pair.txt")
    assert len(pairs) == 6 and all(len(src) == 2 for _, src in pairs)
    assert len(list((out / "images").glob("*.jpg"))) == 6
    cam = read_cam_txt(out / "cams" / "00000000_cam.txt")
    views = read_views_json_after(project, tmp_path)
    np.testing.assert_allclose(cam.K[:2, 2], views.references[0].K[:2, 2] - 0.5)
    assert cam.depth_num == 192
    assert cam.depth_min == pytest.approx(views.references[0].depth_range[0])
    assert_input_error(run("export", "mvsnet", tmp_path / "nope", "--out", out), "does not exist")


def test_fox_opencv_is_undistorted_first(tmp_path):
    import pycolmap

    # The first 4 views of fox_opencv (OPENCV distortion), so the test undistorts 4 images
    # rather than 50; `aacvp views ../shared/data/fox_opencv` does the same for all of them.
    fox = shared_project("fox_opencv")
    rec = pycolmap.Reconstruction(str(fox / "sparse" / "0"))
    for frame_id in sorted(rec.reg_frame_ids())[4:]:
        rec.deregister_frame(frame_id)
    (tmp_path / "p" / "sparse" / "0").mkdir(parents=True)
    rec.write(str(tmp_path / "p" / "sparse" / "0"))
    (tmp_path / "p" / "images").symlink_to(fox / "images")
    name = rec.images[sorted(rec.reg_image_ids())[0]].name
    result = run("views", tmp_path / "p", "--ref", name)
    assert result.exit_code == 0, result.output
    assert "Undistorting 4 images (camera model OPENCV)" in " ".join(result.stderr.split())
    assert (tmp_path / "p" / "aacvp" / "undistorted" / "sparse").is_dir()
    assert "1067x1897" in result.stdout
    again = run("views", tmp_path / "p", "--ref", name)
    assert again.exit_code == 0 and "Using the undistorted images already" in again.stderr
