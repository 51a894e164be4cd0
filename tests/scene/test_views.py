"""Source-view selection: the angle weight, a hand-built scene with known angles, COLMAP."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from aacvp_cli.inference.plan import plan_depth
from aacvp_cli.scene.colmap import load_scene
from aacvp_cli.scene.model import Scene, View
from aacvp_cli.scene.views import (
    DEPTH_MIN_SOURCES,
    angle_weight,
    score_matrix,
    select_sources,
)
from tests.colmap_projects import look_at, make_project, shared_project, synthesize

K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
RADIUS = 10.0


def ring_camera(angle_deg: float, image_id: int) -> View:
    """A camera on a circle of radius 10 around the origin, ``angle_deg`` from the +z axis."""
    a = np.radians(angle_deg)
    center = RADIUS * np.array([np.sin(a), 0.0, -np.cos(a)])
    return View(image_id=image_id, name=f"cam{image_id}.png", path=Path(f"cam{image_id}.png"),
                K=K, cam_from_world=look_at(center, np.zeros(3)), width=64, height=48)


def ring_scene(angles: list[float], num_points: int = 20, radius: float = 1e-3) -> Scene:
    """Views at ``angles`` (degrees) all seeing ``num_points`` points near the origin."""
    rng = np.random.default_rng(1)
    points = rng.normal(scale=radius, size=(num_points, 3))
    views = [ring_camera(a, i + 1) for i, a in enumerate(angles)]
    ids = np.arange(num_points, dtype=np.int64) + 100
    for view in views:
        view.point_ids = ids.copy()
    tracks = [np.arange(len(views)) for _ in range(num_points)]
    return Scene(views=views, points=points, point_ids=ids, tracks=tracks,
                 image_dir=Path("."), model_dir=Path("."))


def test_angle_weight_shape():
    angles = np.array([0.5, 0.99, 1.0, 4.0, 5.0, 6.0, 15.0, 25.0])
    expected = [0, 0, np.exp(-8), np.exp(-0.5), 1.0, np.exp(-0.005), np.exp(-0.5), np.exp(-2)]
    np.testing.assert_allclose(angle_weight(angles), expected, rtol=1e-12)


def test_three_cameras_with_known_angles():
    # Reference at 0 deg; sources at 5 deg (best), 15 deg (one sigma above) and 0.5 deg
    # (under 1 deg: no score at all).
    scene = ring_scene([0.0, 15.0, 5.0, 0.5])
    centers = np.array([v.center for v in scene.views])
    scores, shared = score_matrix(scene.points, scene.tracks, centers)
    assert scores.shape == (4, 4) and shared.dtype == np.int64
    np.testing.assert_allclose(scores, scores.T)
    assert np.all(np.diag(scores) == 0) and np.all(np.diag(shared) == 0)
    np.testing.assert_allclose(scores[0, 2], 20 * 1.0, rtol=1e-3)
    np.testing.assert_allclose(scores[0, 1], 20 * np.exp(-0.5), rtol=1e-3)
    assert scores[0, 3] == 0 and shared[0, 3] == 20
    (sel,) = select_sources(scene, num_src=2, refs=[0])
    assert sel.sources == [2, 1] and sel.shared == [20, 20] and not sel.fallback
    np.testing.assert_allclose(sel.scores, [scores[0, 2], scores[0, 1]])


def test_topping_up_with_a_nearby_camera():
    scene = ring_scene([0.0, 15.0, 5.0, 0.5])
    (sel,) = select_sources(scene, num_src=3, refs=[0])
    assert sel.sources == [2, 1, 3] and sel.fallback and sel.scores[2] == 0


def test_depth_maps_top_up_only_to_two_sources():
    # Views 2 and 1 triangulate the reference's points; view 3 (0.5 deg) does not: a depth
    # map averages its sources, so it is left out once two scored ones exist.
    scene = ring_scene([0.0, 15.0, 5.0, 0.5])
    (sel,) = select_sources(scene, num_src=3, refs=[0], min_sources=DEPTH_MIN_SOURCES)
    assert sel.sources == [2, 1] and not sel.fallback
    (entry,) = plan_depth(scene, refs=[0], num_src=3).entries
    assert [s.name for s in entry.sources] == [scene.views[2].name, scene.views[1].name]
    # One scored source: topped up to two.
    scene = ring_scene([0.0, 5.0, 0.5])
    (sel,) = select_sources(scene, num_src=4, refs=[0], min_sources=DEPTH_MIN_SOURCES)
    assert sel.sources == [1, 2] and sel.fallback


def test_fallback_for_an_isolated_view_warns(caplog):
    scene = ring_scene([0.0, 5.0, 10.0, 90.0, 3.0])
    scene.tracks = [np.array([0, 1, 2]) for _ in scene.tracks]  # views 3 and 4 see nothing
    with caplog.at_level(logging.WARNING, logger="aacvp_cli"):
        (sel,) = select_sources(scene, num_src=2, refs=[4])
    assert sel.fallback and sel.scores == [0.0, 0.0]
    assert sel.sources == [1, 0]  # nearest similar directions: 2 deg and 3 deg away; not 90
    assert "1 image shares almost no well-triangulated sparse point" in caplog.text
    assert "(cam5.png)" in caplog.text


def test_scores_are_chunk_independent(monkeypatch):
    rng = np.random.default_rng(0)
    centers = rng.normal(size=(30, 3)) * 5
    points = rng.normal(size=(500, 3))
    tracks = [rng.choice(30, size=rng.integers(2, 9), replace=False) for _ in range(500)]
    reference = score_matrix(points, tracks, centers)
    import aacvp_cli.scene.views as views

    monkeypatch.setattr(views, "CHUNK_PAIRS", 7)
    monkeypatch.setattr(views, "FLUSH_PAIRS", 50)
    chunked = score_matrix(points, tracks, centers)
    np.testing.assert_allclose(chunked[0], reference[0])
    np.testing.assert_array_equal(chunked[1], reference[1])
    assert reference[1].sum() == sum(len(t) * (len(t) - 1) for t in tracks)


def test_empty_model_scores_zero():
    scores, shared = score_matrix(np.zeros((0, 3)), [], np.zeros((3, 3)))
    assert scores.shape == (3, 3) and not scores.any() and not shared.any()


def test_shared_counts_match_pycolmap(tmp_path):
    rec = synthesize(num_views=6, num_points=150)
    project = make_project(tmp_path, rec=rec)
    scene = load_scene(project, out_dir=tmp_path / "out")
    _, shared = score_matrix(scene.points, scene.tracks, np.array([v.center for v in scene.views]))
    model = pycolmap.MVSModel()
    model.read_from_colmap(str(project), "sparse/0", "images")
    for i, counts in enumerate(model.compute_shared_points()):
        ref = scene.view_index(model.get_image_name(i))
        for j, count in counts.items():
            assert shared[ref, scene.view_index(model.get_image_name(j))] == count


def test_temple_ring_sources_are_ring_neighbours():
    scene = load_scene(shared_project("temple_ring"))
    centers = np.array([v.center for v in scene.views])
    offset = centers - centers.mean(axis=0)
    _, _, axes = np.linalg.svd(offset)
    azimuth = np.degrees(np.arctan2(offset @ axes[1], offset @ axes[0]))
    for sel in select_sources(scene, num_src=2):
        gaps = [abs((azimuth[s] - azimuth[sel.ref] + 180) % 360 - 180) for s in sel.sources]
        assert max(gaps) < 30, (scene.views[sel.ref].name, gaps)


@pytest.mark.parametrize("name", ["dino_sparse_ring"])
def test_isolated_real_views_get_fallback_sources(name):
    scene = load_scene(shared_project(name))
    selections = select_sources(scene, num_src=4)
    assert all(len(sel.sources) == 4 for sel in selections)
    isolated = [sel for sel in selections if len(scene.views[sel.ref].point_ids) == 0]
    assert isolated and all(sel.fallback for sel in isolated)
