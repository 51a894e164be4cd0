"""The facade family of synthetic scenes: the clutter family with nothing near the lens and no
far backdrop, so that its depth ranges are those of photographed rooms and buildings."""

from __future__ import annotations

import numpy as np
import pytest

from aacvp_cli.data.datasets import cache_scene, list_cached, missing_seeds
from aacvp_cli.data.synthetic import FACADE_NEAR, generate_scene

SIZE = (96, 72)
SEEDS = range(6)


def _depths_in_units(scene) -> list[np.ndarray]:
    """Each view's valid z-depths in canonical units (cameras about 1 unit from the target)."""
    return [d[d > 0] / scene.info["metres_per_unit"] for d in scene.depths]


@pytest.fixture(scope="module")
def families():
    return {family: [generate_scene(seed, num_views=5, size=SIZE, family=family)
                     for seed in SEEDS] for family in ("facade", "clutter")}


def test_same_seed_same_facade_and_not_the_clutter_scene(families):
    again = generate_scene(0, num_views=5, size=SIZE, family="facade")
    assert np.array_equal(families["facade"][0].depths, again.depths)
    assert np.array_equal(families["facade"][0].images, again.images)
    assert not np.array_equal(families["facade"][0].depths, families["clutter"][0].depths)
    assert families["facade"][0].info["family"] == "facade"


def test_nothing_near_the_lens_and_narrower_ranges_than_clutter(families):
    nearest, ratios = {}, {}
    for family, scenes in families.items():
        depths = [z for scene in scenes for z in _depths_in_units(scene)]
        nearest[family] = min(float(z.min()) for z in depths)
        ratios[family] = [np.percentile(z, 99) / np.percentile(z, 1) for z in depths]
    # z-depth is at most the distance, so allow the share of FACADE_NEAR a slanted ray loses
    assert nearest["facade"] > 0.8 * FACADE_NEAR[0] > nearest["clutter"]
    assert np.median(ratios["facade"]) < 0.8 * np.median(ratios["clutter"])
    assert max(ratios["facade"]) < 10.0 < max(ratios["clutter"])


def test_every_view_sees_a_surface_and_sparse_points_exist(families):
    for scene in families["facade"]:
        assert all((d > 0).mean() > 0.99 for d in scene.depths), "indoors: walls everywhere"
        assert len(scene.points) > 30


def test_cache_keeps_the_facade_family_apart(tmp_path):
    cache = tmp_path / "cache"
    clutter = cache_scene(cache, 2, 3, (48, 32))
    facade = cache_scene(cache, 2, 3, (48, 32), family="facade")
    assert facade.name == "facade_000002.npz"
    assert list_cached(cache) == sorted([clutter, facade])
    assert missing_seeds(cache, range(4), "facade") == [0, 1, 3]
