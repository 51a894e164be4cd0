"""The texture floor (--min-texture) and the photometric test (--max-color-diff) of fusion.

Exact depth maps of a synthetic scene, with the *images* edited: depth stays consistent, so
only these two filters can remove the edited pixels.
"""

from __future__ import annotations

import dataclasses
import shutil

import cv2
import numpy as np
import pytest

from aacvp_cli.config import FusionConfig
from aacvp_cli.errors import InputError
from aacvp_cli.fusion.engine import MAX_PHOTO_VETOES
from aacvp_cli.fusion.fuse import run_fusion
from aacvp_cli.fusion.inputs import texture
from aacvp_cli.io.ply import read_ply
from tests.fusion.scenes import GtRun, gt_points, surface_distance

CONFIG = FusionConfig(preview=False)


@pytest.fixture()
def run(gt, tmp_path) -> GtRun:
    project = shutil.copytree(gt.project, tmp_path / "project")
    return GtRun(project, project / "aacvp", gt.scene, gt.depths)


def kept(run: GtRun, name: str) -> np.ndarray:
    return cv2.imread(str(run.layout.mask(name)), cv2.IMREAD_GRAYSCALE) > 0


def edit_image(run: GtRun, name: str, edit) -> None:
    path = run.project / "images" / name
    image = cv2.imread(str(path))
    edit(image)
    cv2.imwrite(str(path), image)


def test_texture_is_the_windowed_standard_deviation():
    rng = np.random.default_rng(0)
    grey = rng.uniform(0, 255, (20, 30)).astype(np.float32)
    got = texture(grey, window=5)
    want = np.array([[grey[r - 2 : r + 3, c - 2 : c + 3].std() for c in range(2, 28)]
                     for r in range(2, 18)])
    assert np.allclose(got[2:18, 2:28], want, atol=1e-2)
    assert np.allclose(texture(np.full((9, 9), 77.0, np.float32)), 0.0, atol=1e-3)


def test_min_texture_drops_plain_regions(run):
    name = run.scene.names[1]
    rows, cols = slice(30, 90), slice(40, 120)
    run_fusion(run.project, run.out, CONFIG)
    assert kept(run, name)[rows, cols].mean() > 0.2

    def flatten(image):
        image[rows, cols] = 128

    edit_image(run, name, flatten)
    textured = dataclasses.replace(CONFIG, min_texture=2.0)
    result = run_fusion(run.project, run.out, textured)
    inner = kept(run, name)[35:85, 45:115]  # the 5x5 window reaches 2 pixels out
    assert inner.mean() < 0.01
    assert kept(run, name)[:, 125:].mean() > 0.2  # the rest of the view is still fused
    assert result.stats.textured < result.stats.confident
    flat = dataclasses.replace(CONFIG, min_texture=1e4)
    with pytest.raises(InputError, match="--min-texture 10000 removed every pixel"):
        run_fusion(run.project, run.out, flat)


def test_max_color_diff_rejects_what_the_neighbours_see_differently(run):
    name = run.scene.names[2]
    rows, cols = slice(30, 90), slice(40, 120)
    run_fusion(run.project, run.out, CONFIG)
    assert kept(run, name)[rows, cols].mean() > 0.2

    def shift(image):  # 100 grey levels brighter if dark on average, else darker
        region = image[rows, cols].astype(np.int16)
        step = 100 if region.mean() < 128 else -100
        image[rows, cols] = np.clip(region + step, 0, 255)

    edit_image(run, name, shift)
    run_fusion(run.project, run.out, CONFIG)
    assert kept(run, name)[rows, cols].mean() > 0.2  # geometry alone cannot tell
    photometric = dataclasses.replace(CONFIG, max_color_diff=20.0)
    result = run_fusion(run.project, run.out, photometric)
    assert kept(run, name)[35:85, 45:115].mean() < 0.05
    dist = surface_distance(run.scene, read_ply(result.cloud).xyz)
    assert np.mean(dist[np.isfinite(dist)] <= 1e-3 * run.size) > 0.99


def _paint_where_seen(run: GtRun, ref: int, rows: slice, cols: slice, views: list[int]) -> None:
    """Paint white, in ``views``, the pixels where the ref's pixels ``rows x cols`` are seen."""
    scene = run.scene
    region = np.zeros_like(scene.depths)
    region[ref][rows, cols] = scene.depths[ref][rows, cols]
    world = gt_points(dataclasses.replace(scene, depths=region), ref)
    for view in views:
        other = scene.cam_from_world[view]
        uvw = (world @ other[:3, :3].T + other[:3, 3]) @ scene.K[view].T
        u, v = np.floor(uvw[:, :2] / uvw[:, 2:]).astype(int).T
        height, width = scene.depths[view].shape
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        paint = np.zeros((height, width), np.uint8)
        paint[v[inside], u[inside]] = 1
        paint = cv2.dilate(paint, np.ones((5, 5), np.uint8)) > 0

        def whiten(image, paint=paint):
            image[paint] = 255

        edit_image(run, scene.names[view], whiten)


def test_neighbours_that_should_see_a_point_veto_it(run):
    """A point seen in another colour by more than MAX_PHOTO_VETOES neighbours is dropped even
    when enough other neighbours agree with it (here min_views 1)."""
    ref, rows, cols = 0, slice(40, 80), slice(50, 110)
    name = run.scene.names[ref]
    config = dataclasses.replace(CONFIG, min_views=1, max_color_diff=40.0)
    run_fusion(run.project, run.out, config, refs=[name])
    assert kept(run, name)[rows, cols].mean() > 0.5
    _paint_where_seen(run, ref, rows, cols, views=list(range(1, MAX_PHOTO_VETOES + 2)))
    run_fusion(run.project, run.out, config, refs=[name])
    assert kept(run, name)[rows, cols].mean() < 0.1
    assert kept(run, name)[:, 120:].mean() > 0.2


def test_bad_photometric_options(gt):
    for change, fragment in [({"min_texture": -1.0}, "--min-texture"),
                             ({"max_color_diff": 0.0}, "--max-color-diff")]:
        with pytest.raises(InputError, match=fragment):
            run_fusion(gt.project, gt.out, dataclasses.replace(CONFIG, **change))

