"""``sparse_check`` on synthetic scenes whose depth maps hold the sparse points' exact depths."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from aacvp_cli.data.synthetic import generate_scene, write_colmap_project
from aacvp_cli.errors import InputError
from aacvp_cli.evaluation.maps import scaled_K
from aacvp_cli.evaluation.sparse import check_scene, observation_rows, sparse_check
from aacvp_cli.io.pfm import write_pfm
from aacvp_cli.io.views_json import ReferenceEntry, ViewsFile, write_views_json

SIZE = (96, 72)
SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"


def _pixels(scene, K, view, points):
    cam = points @ scene.cam_from_world[view, :3, :3].T + scene.cam_from_world[view, :3, 3]
    uv = (cam @ K.T)[:, :2] / cam[:, 2:]
    return np.floor(uv).astype(np.int64), cam[:, 2]


def _without_collisions(scene, K):
    """The scene minus points that share a depth-map pixel with another point in some view."""
    owners: dict = {}
    for index, (point, track) in enumerate(zip(scene.points, scene.tracks, strict=True)):
        for view in track:
            col, row = _pixels(scene, K, view, point[None])[0][0]
            owners.setdefault((int(view), int(row), int(col)), []).append(index)
    bad = {i for indices in owners.values() if len(indices) > 1 for i in indices}
    keep = [i for i in range(len(scene.points)) if i not in bad]
    assert len(keep) > 0.5 * len(scene.points), (len(keep), len(scene.points))
    return replace(scene, points=scene.points[keep], tracks=[scene.tracks[i] for i in keep],
                   observations=[scene.observations[i] for i in keep])


def _exact_maps(scene, K, size):
    """Per view: the true surface depth, with each observed point's own depth at its pixel."""
    maps = []
    for view in range(len(scene.names)):
        depth = np.full((size[1], size[0]), 1.0, np.float32)
        if size == SIZE:
            depth = scene.depths[view].copy()
        rows = [i for i, t in enumerate(scene.tracks) if view in t]
        pix, z = _pixels(scene, K, view, scene.points[rows])
        depth[pix[:, 1], pix[:, 0]] = z
        maps.append(depth)
    return maps


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("sparse")
    scene = generate_scene(11, num_views=4, size=SIZE)
    for size in (SIZE, (SIZE[0] // 2, SIZE[1] // 2)):
        scene = _without_collisions(scene, scaled_K(scene.K[0], SIZE, size))
    write_colmap_project(scene, root / "proj")
    return root, scene


def test_exact_point_depths_give_one_within_1pct(project):
    root, scene = project
    run = root / "run_full"
    for name, depth in zip(scene.names, _exact_maps(scene, scene.K[0], SIZE), strict=True):
        write_pfm(run / "depth" / f"{name}.pfm", depth)
    report = sparse_check(root / "proj", run)
    overall = report.overall.to_dict()
    assert overall["observations"] == sum(len(t) for t in scene.tracks)
    assert overall["within_1pct"] == 1.0 and overall["coverage"] == 1.0
    assert overall["median_rel"] < 1e-6 and not report.to_dict()["flagged"]
    assert 0 < overall["baseline_within_1pct"] < 0.5  # a room is not at one depth


def test_processed_grid_from_views_json(project):
    root, scene = project
    size = (SIZE[0] // 2, SIZE[1] // 2)
    Kp = scaled_K(scene.K[0], SIZE, size)
    run = root / "run_half"
    entries = []
    for view, (name, depth) in enumerate(zip(scene.names, _exact_maps(scene, Kp, size),
                                             strict=True)):
        write_pfm(run / "depth" / f"{name}.pfm", depth)
        entries.append(ReferenceEntry(name, view + 1, scene.K[0], *SIZE, [], (0.1, 10.0),
                                      extra={"processed": {"width": size[0], "height": size[1],
                                                           "K": Kp.tolist()}}))
    write_views_json(run / "views.json", ViewsFile(entries))
    assert sparse_check(root / "proj", run).overall.to_dict()["within_1pct"] == 1.0
    (run / "views.json").unlink()  # without it: the full K scaled to the map (the same here)
    assert sparse_check(root / "proj", run).overall.to_dict()["within_1pct"] == 1.0


def test_wrong_map_is_flagged_and_missing_map_counts(project):
    root, scene = project
    run = root / "run_bad"
    maps = _exact_maps(scene, scene.K[0], SIZE)
    for view, (name, depth) in enumerate(zip(scene.names, maps, strict=True)):
        if view == 3:
            continue
        write_pfm(run / "depth" / f"{name}.pfm", depth * (1.2 if view == 1 else 1.0))
    report = sparse_check(root / "proj", run)
    rows = {i.name: i for i in report.images}
    assert report.to_dict()["flagged"] == [scene.names[1], scene.names[3]]
    assert rows[scene.names[1]].shares()[0] == 0.0 and rows[scene.names[3]].status == "missing"
    seen = sum(rows[n].observations for n in scene.names if n != scene.names[3])
    good = sum(rows[n].observations for n in (scene.names[0], scene.names[2]))
    assert report.overall.shares()[0] == pytest.approx(good / (seen + rows[scene.names[3]]
                                                               .observations))
    kept = sparse_check(root / "proj", run, skip_missing=True)
    assert kept.skipped == [scene.names[3]] and len(kept.images) == 3
    assert kept.overall.shares()[0] == pytest.approx(good / seen)


def test_a_point_subset_and_a_view_subset_count_only_their_observations(project):
    from aacvp_cli.scene.colmap import load_scene

    root, scene = project
    run = root / "run_subset"
    for view, (name, depth) in enumerate(zip(scene.names, _exact_maps(scene, scene.K[0], SIZE),
                                             strict=True)):
        write_pfm(run / "depth" / f"{name}.pfm", depth * (1.2 if view == 0 else 1.0))
    loaded = load_scene(root / "proj", out_dir=run, check_images=False)
    points = np.zeros(len(loaded.points), bool)
    points[::3] = True  # a held-out split, say
    report = check_scene(loaded, run, points=points, views=[0, 2])
    rows = observation_rows(loaded)
    expected = [int(points[rows[v]].sum()) for v in (0, 2)]
    assert [i.name for i in report.images] == [loaded.views[0].name, loaded.views[2].name]
    assert [i.observations for i in report.images] == expected
    # view 0 is 20 % off everywhere, view 2 exact: the pooled share is view 2's share
    assert report.overall.shares()[0] == pytest.approx(expected[1] / sum(expected))


def test_errors(project, tmp_path):
    root, _ = project
    with pytest.raises(InputError, match="No run folder"):
        sparse_check(root / "proj", tmp_path / "nothing")
    write_pfm(tmp_path / "run" / "depth" / "other.png.pfm", np.ones((4, 4), np.float32))
    with pytest.raises(InputError, match="belongs to a registered image"):
        sparse_check(root / "proj", tmp_path / "run")


@pytest.mark.skipif(not (SHARED / "temple_ring").is_dir(), reason="../shared/data is absent")
def test_temple_observation_count_matches_the_readme():
    from aacvp_cli.scene.colmap import load_scene

    scene = load_scene(SHARED / "temple_ring", check_images=False)
    rows = observation_rows(scene)
    assert len(rows) == 47 and sum(len(r) for r in rows) == 43_340
