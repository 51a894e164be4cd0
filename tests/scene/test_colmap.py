"""Scene loading: project layouts, registered images, undistortion, bad input, projection."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pycolmap
import pytest

from aacvp_cli.errors import InputError
from aacvp_cli.geometry.camera import project, transform, unproject
from aacvp_cli.scene import colmap
from aacvp_cli.scene.colmap import load_scene, registered_count, resolve_project
from tests.colmap_projects import make_project, make_split_project, shared_project, synthesize


@pytest.mark.parametrize("layout", ["sparse0", "sparse", "dense", "model"])
def test_layouts_load_the_same_scene(tmp_path, layout):
    rec = synthesize(num_views=4, num_points=60)
    path = make_project(tmp_path / layout, layout=layout, rec=rec)
    scene = load_scene(path, out_dir=tmp_path / "out")
    assert [v.image_id for v in scene.views] == sorted(rec.reg_image_ids())
    assert len(scene.points) == rec.num_points3D()
    assert all(v.path.is_file() for v in scene.views)


def test_text_model_and_images_option(tmp_path):
    rec = synthesize(num_views=3, num_points=40)
    make_project(tmp_path / "p", text=True, rec=rec)
    moved = tmp_path / "elsewhere"
    shutil.move(tmp_path / "p" / "images", moved)
    scene = load_scene(tmp_path / "p", images=moved, out_dir=tmp_path / "out")
    assert scene.image_dir == moved.resolve()
    assert len(scene.views) == 3


def test_scene_matches_pycolmap(tmp_path):
    rec = synthesize(num_views=5, num_points=80)
    scene = load_scene(make_project(tmp_path, rec=rec), out_dir=tmp_path / "out")
    for view in scene.views:
        image = rec.images[view.image_id]
        np.testing.assert_allclose(view.center, image.projection_center(), atol=1e-9)
        np.testing.assert_allclose(view.viewing_direction, image.viewing_direction(), atol=1e-9)
        observed = {p.point3D_id for p in image.points2D if p.has_point3D()}
        assert set(view.point_ids.tolist()) == observed
    for row, pid in enumerate(scene.point_ids):
        np.testing.assert_allclose(scene.points[row], rec.points3D[int(pid)].xyz)
        track = rec.points3D[int(pid)].track.elements
        expected = sorted(scene.view_index(e.image_id) for e in track)
        assert scene.tracks[row].tolist() == expected


def test_projection_round_trip_matches_pycolmap(tmp_path):
    rec = synthesize(num_views=3, num_points=50)
    scene = load_scene(make_project(tmp_path, rec=rec), out_dir=tmp_path / "out")
    camera = rec.cameras[rec.images[scene.views[0].image_id].camera_id]
    view = scene.views[0]
    cam_points = transform(scene.points, view.cam_from_world)
    uv, z = project(cam_points, view.K)
    np.testing.assert_allclose(uv, camera.img_from_cam(cam_points), atol=1e-9)
    np.testing.assert_allclose(unproject(uv, z, view.K), cam_points, atol=1e-9)
    image = rec.images[view.image_id]
    observed = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
    rows = scene.point_index(np.array([pid for _, pid in observed]))
    uv_obs, _ = project(transform(scene.points[rows], view.cam_from_world), view.K)
    np.testing.assert_allclose(uv_obs, np.array([xy for xy, _ in observed]), atol=1e-6)


def test_distorted_camera_is_undistorted_once_then_reused(tmp_path, caplog):
    path = make_project(tmp_path / "p", camera_model="SIMPLE_RADIAL", num_views=3,
                        num_points=40)
    out = tmp_path / "out"
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        scene = load_scene(path, out_dir=out)
    assert "Undistorting 3 images (camera model SIMPLE_RADIAL)" in caplog.text
    assert scene.model_dir == (out / "undistorted" / "sparse").resolve()
    assert all(v.path.parent == (out / "undistorted" / "images").resolve() for v in scene.views)
    undistorted = pycolmap.Reconstruction(str(out / "undistorted" / "sparse"))
    assert {c.model.name for c in undistorted.cameras.values()} == {"PINHOLE"}
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        again = load_scene(path, out_dir=out)
    assert "Using the undistorted images already in" in caplog.text
    assert "Undistorting" not in caplog.text
    np.testing.assert_allclose(again.views[0].K, scene.views[0].K)


def test_missing_path_and_no_model(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        resolve_project(tmp_path / "nope")
    (tmp_path / "empty" / "images").mkdir(parents=True)
    with pytest.raises(InputError, match="No COLMAP model found"):
        resolve_project(tmp_path / "empty")


def _model_lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "models; using" in r.getMessage()]


@pytest.mark.parametrize("text", [False, True])
def test_several_models_take_the_one_with_most_registered_images(tmp_path, caplog, text):
    make_split_project(tmp_path, sizes=(2, 5, 3), text=text)
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        paths = resolve_project(tmp_path)
    assert paths.model_dir == tmp_path / "sparse" / "1"
    assert paths.root == tmp_path and paths.image_dir == tmp_path / "images"
    assert _model_lines(caplog) == [
        "sparse/ holds 3 models; using sparse/1, which has the most registered images (5; "
        "sparse/0: 2, sparse/2: 3). Pass --model N to choose another."]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        scene = load_scene(tmp_path, out_dir=tmp_path / "out")
    assert len(scene.views) == 5 and scene.model_dir == (tmp_path / "sparse" / "1").resolve()
    assert len(_model_lines(caplog)) == 1


def test_model_option_picks_sparse_n(tmp_path, caplog):
    make_split_project(tmp_path, sizes=(2, 5))
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        paths = resolve_project(tmp_path, model=0)
        scene = load_scene(tmp_path, out_dir=tmp_path / "out", model=0)
    assert paths.model_dir == tmp_path / "sparse" / "0" and paths.root == tmp_path
    assert len(scene.views) == 2 and not _model_lines(caplog)


def test_model_option_missing_or_not_a_model_names_the_models(tmp_path):
    make_split_project(tmp_path, sizes=(2, 5))
    (tmp_path / "sparse" / "7").mkdir()
    for model in (5, 7):
        with pytest.raises(InputError) as err:
            resolve_project(tmp_path, model=model)
        assert str(err.value) == (f"--model {model}: {tmp_path / 'sparse' / str(model)} is not a "
                                  "COLMAP model folder; its models are sparse/0, sparse/1.")
    with pytest.raises(InputError, match="is a model folder itself"):
        resolve_project(tmp_path / "sparse" / "1", model=0)
    make_project(tmp_path / "flat", layout="sparse", rec=synthesize(num_views=2, num_points=10))
    with pytest.raises(InputError, match="has no numbered model folder in sparse/"):
        resolve_project(tmp_path / "flat", model=0)


def test_ties_take_the_lowest_number(tmp_path, caplog):
    make_split_project(tmp_path, sizes=(2, 3, 3))
    with caplog.at_level(logging.INFO, logger="aacvp_cli"):
        assert resolve_project(tmp_path).model_dir == tmp_path / "sparse" / "1"
    assert "using sparse/1, which has the most registered images (3; sparse/0: 2, sparse/2: 3)" \
        in _model_lines(caplog)[0]


@pytest.mark.parametrize("layout", ["sparse0", "sparse", "model"])
def test_single_model_projects_read_no_model_file_and_say_nothing(tmp_path, caplog, monkeypatch,
                                                                  layout):
    path = make_project(tmp_path / layout, layout=layout,
                        rec=synthesize(num_views=3, num_points=20))
    (tmp_path / layout / "sparse" / "3").mkdir()  # an empty numbered folder is not a model
    counted = []
    monkeypatch.setattr(colmap, "registered_count", lambda m: counted.append(m) or 0)
    with caplog.at_level(logging.DEBUG, logger="aacvp_cli"):
        paths = resolve_project(path)
    expected = tmp_path / layout / "sparse" / ("" if layout == "sparse" else "0")
    assert paths.model_dir == expected and paths.root == tmp_path / layout
    assert not counted and not caplog.records


def test_registered_count_matches_pycolmap(tmp_path):
    rec = synthesize(num_views=5, num_points=30)
    rec.deregister_frame(sorted(rec.reg_frame_ids())[2])
    for kind, write in (("bin", rec.write), ("txt", rec.write_text)):
        (tmp_path / kind).mkdir()
        write(str(tmp_path / kind))
        assert registered_count(tmp_path / kind) == 4
        assert pycolmap.Reconstruction(str(tmp_path / kind)).num_reg_images() == 4
    text = tmp_path / "txt" / "images.txt"  # a hand-written file without the count comment
    text.write_text("".join(line for line in text.read_text().splitlines(keepends=True)
                            if not line.startswith("#")))
    assert colmap._header_count(tmp_path / "txt") is None
    assert registered_count(tmp_path / "txt") == 4


def test_no_registered_images(tmp_path):
    rec = synthesize(num_views=2, num_points=10)
    for frame_id in list(rec.reg_frame_ids()):
        rec.deregister_frame(frame_id)
    make_project(tmp_path, rec=rec)
    with pytest.raises(InputError, match="no registered images"):
        load_scene(tmp_path, out_dir=tmp_path / "out")


def test_missing_images_are_named(tmp_path):
    rec = synthesize(num_views=8, num_points=20)
    make_project(tmp_path, rec=rec)
    names = sorted(im.name for im in rec.images.values())
    for name in names[:7]:
        (tmp_path / "images" / name).unlink()
    with pytest.raises(InputError) as err:
        load_scene(tmp_path, out_dir=tmp_path / "out")
    message = str(err.value)
    assert "7 of 8 registered images are missing" in message
    assert names[0] in message and ", ..." in message and names[7] not in message


def test_image_size_mismatch_names_the_file(tmp_path):
    import cv2

    rec = synthesize(num_views=3, num_points=20)
    make_project(tmp_path, rec=rec)
    name = rec.images[rec.reg_image_ids()[0]].name
    cv2.imwrite(str(tmp_path / "images" / name), np.zeros((10, 20, 3), np.uint8))
    with pytest.raises(InputError, match=f"{name} is 20x10 pixels but its camera says 64x48"):
        load_scene(tmp_path, out_dir=tmp_path / "out")


def test_corrupt_image_is_an_input_error(tmp_path):
    rec = synthesize(num_views=3, num_points=20)
    make_project(tmp_path, rec=rec)
    name = rec.images[rec.reg_image_ids()[1]].name
    (tmp_path / "images" / name).write_bytes(b"not an image at all")
    with pytest.raises(InputError, match="Cannot decode the image"):
        load_scene(tmp_path, out_dir=tmp_path / "out")


def test_temple_ring_loads():
    scene = load_scene(shared_project("temple_ring"), check_images=True)
    assert len(scene.views) == 47 and len(scene.points) == 9271
    assert all(v.width == 640 and v.height == 480 for v in scene.views)
