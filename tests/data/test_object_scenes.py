"""The single-object family of synthetic scenes: one object on black, long lenses on a ring."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from aacvp_cli.cli.app import app
from aacvp_cli.data.cameras import OBJECT_FOV_RANGE, camera_centres
from aacvp_cli.data.datasets import cache_scene, list_cached, missing_seeds
from aacvp_cli.data.synthetic import generate_scene

SIZE = (96, 72)
SEEDS = range(6)


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(seed, num_views=5, size=SIZE, family="object") for seed in SEEDS]


def test_same_seed_same_object_and_not_the_clutter_scene(scenes):
    again = generate_scene(0, num_views=5, size=SIZE, family="object")
    assert np.array_equal(scenes[0].images, again.images)
    assert np.array_equal(scenes[0].depths, again.depths)
    clutter = generate_scene(0, num_views=5, size=SIZE)
    assert not np.array_equal(scenes[0].depths, clutter.depths)
    assert scenes[0].info["family"] == "object" and clutter.info["family"] == "clutter"
    with pytest.raises(ValueError, match="family"):
        generate_scene(0, num_views=5, size=SIZE, family="forest")


def test_long_lenses_on_a_ring_looking_at_the_object(scenes):
    for scene in scenes:
        fov = np.degrees(2 * np.arctan(0.5 * SIZE[0] / scene.K[:, 0, 0]))
        assert np.all((fov >= OBJECT_FOV_RANGE[0] - 0.1) & (fov <= OBJECT_FOV_RANGE[1] + 0.1))
        centres = camera_centres(scene.cam_from_world)
        distances = np.linalg.norm(centres - centres.mean(0), axis=1)
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        assert np.all(steps > 0.05 * np.median(np.linalg.norm(centres, axis=1))), \
            "neighbours are several degrees apart"
        assert distances.std() < distances.mean(), "cameras spread on an arc, not a cluster"
        # the object sits in the middle of every view
        height, width = scene.depths.shape[1:]
        for depth in scene.depths:
            rows, cols = np.nonzero(depth > 0)
            assert rows.size > 0.05 * depth.size
            assert abs(np.median(cols) - width / 2) < 0.3 * width
            assert abs(np.median(rows) - height / 2) < 0.3 * height


def test_background_is_black_without_depth_and_depth_extent_is_narrow(scenes):
    black, ratios = [], []
    for scene in scenes:
        missing = scene.depths == 0
        if missing.any():
            black.append(np.median(scene.images[missing]))
        for depth in scene.depths:
            valid = depth[depth > 0]
            ratios.append(np.percentile(valid, 99) / np.percentile(valid, 1))
    assert black and max(black) < 12, "rays that miss see black and have no depth"
    assert np.median(ratios) < 1.6, "an object seen from afar spans a narrow depth range"


def test_sparse_points_lie_on_the_surface_their_views_see(scenes):
    for scene in scenes:
        assert len(scene.points) > 30
        rel = []
        for point, views in zip(scene.points, scene.tracks, strict=True):
            pose, K = scene.cam_from_world[views[0]], scene.K[views[0]]
            cam = pose[:3, :3] @ point + pose[:3, 3]
            u, v = (K @ cam)[:2] / cam[2]
            d = scene.depths[views[0], int(v), int(u)]
            rel.append(abs(d - cam[2]) / cam[2] if d > 0 else 1.0)
        assert np.median(rel) < 0.005


def test_cache_keeps_families_apart_and_lists_both(tmp_path):
    cache = tmp_path / "cache"
    clutter = cache_scene(cache, 3, 3, (48, 32))
    obj = cache_scene(cache, 3, 3, (48, 32), family="object")
    assert clutter.name == "scene_000003.npz" and obj.name == "object_000003.npz"
    assert list_cached(cache) == sorted([clutter, obj])
    assert missing_seeds(cache, range(5), "object") == [0, 1, 2, 4]


def test_synth_cli_writes_object_scenes_and_rejects_unknown_families(tmp_path):
    runner = CliRunner()
    out = tmp_path / "objects"
    result = runner.invoke(app, ["synth", str(out), "--views", "3", "--size", "48x32",
                                 "--family", "object"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "scene_0000" / "synth.json").read_text())["family"] == "object"
    bad = runner.invoke(app, ["synth", str(tmp_path / "x"), "--family", "forest"])
    assert bad.exit_code == 2 and "--family" in bad.output
