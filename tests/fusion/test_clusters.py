"""Fusion by clusters: parts fused alone, merged with their overlap's duplicates dropped, give
the single-process cloud (same points where the clusters do not cut, counts within 1 %)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from aacvp_cli.config import FusionConfig
from aacvp_cli.fusion.clusters import cut_clusters, fuse_by_clusters, select_points
from aacvp_cli.fusion.fuse import run_fusion
from aacvp_cli.io.ply import read_ply
from aacvp_cli.io.vis import read_vis, vis_path

CONFIG = FusionConfig(preview=False)


@pytest.fixture()
def run(gt, tmp_path):
    project = shutil.copytree(gt.project, tmp_path / "project")
    return project, project / "aacvp"


def test_cut_keeps_the_order_and_balances():
    assert cut_clusters(list("abcdefg"), 3) == [["a", "b", "c"], ["d", "e", "f"], ["g"]]
    assert cut_clusters(list("ab"), 5) == [["a"], ["b"]]


def test_a_seed_taken_by_an_earlier_reference_is_dropped_and_its_takings_orphaned():
    order = {0: 0, 1: 1, 2: 2}
    # view 0 (first) took pixel 7 of view 1; view 1's point seeded at 7 duplicates it, and
    # that duplicate took pixel 5 of view 2, which nobody else took: an orphan
    first = (np.array([[0, 1]]), np.array([[3, 7]]))
    second = (np.array([[1, 2], [1, -1]]), np.array([[7, 5], [8, -1]]))
    keep, orphans = select_points([first, second], order, part_of={0: 0, 1: 1, 2: 1})
    assert keep[0].tolist() == [True] and keep[1].tolist() == [False, True]
    assert {k: v.tolist() for k, v in orphans.items()} == {2: [5]}
    # in another part, view 2 was never blocked by that duplicate: it seeded pixel 5 itself
    _, orphans = select_points([first, second], order, part_of={0: 0, 1: 1, 2: 2})
    assert orphans == {}
    # the parts' order does not matter, only the references' fusion order
    keep, _ = select_points([second, first], order)
    assert keep[0].tolist() == [False, True] and keep[1].tolist() == [True]
    # a later reference's takings never remove an earlier reference's points
    late = (np.array([[2, 1]]), np.array([[9, 8]]))
    keep, _ = select_points([second, late], order)
    assert keep[0].tolist() == [True, True]


def test_clusters_give_the_single_process_cloud(run, tmp_path):
    project, out = run
    single = read_ply(run_fusion(project, out, CONFIG, cloud=tmp_path / "single.ply").cloud)
    merged = fuse_by_clusters(project, out, CONFIG, 2, cloud=tmp_path / "merged.ply")
    cloud = read_ply(merged.cloud)
    assert abs(len(cloud) - len(single)) <= 0.01 * len(single), (len(cloud), len(single))
    # the first cluster has no earlier one: its points are the single run's, bit for bit
    first = run_fusion(project, out, CONFIG, refs=["0000.png", "0001.png", "0002.png"],
                       cloud=tmp_path / "first.ply")
    head = read_ply(first.cloud).xyz
    assert np.array_equal(cloud.xyz[: len(head)], single.xyz[: len(head)])
    # one reference per cluster: nothing was blocked inside a part, so the replay is exact
    alone = read_ply(fuse_by_clusters(project, out, CONFIG, 6, cloud=tmp_path / "six.ply").cloud)
    assert np.array_equal(alone.xyz, single.xyz) and np.array_equal(alone.colors, single.colors)
    # every point once: no two within a hair of each other beyond what the single run has
    def close_pairs(xyz):
        keys = np.floor(xyz / 1e-4).astype(np.int64)
        return len(xyz) - len(np.unique(keys, axis=0))

    assert close_pairs(cloud.xyz) <= close_pairs(single.xyz) + 0.002 * len(single)
    assert len(read_vis(vis_path(merged.cloud))) == len(cloud)
    record = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
    if "fusion" in record:
        assert record["fusion"]["clusters"]["parts"] == 2
    assert not list(tmp_path.glob(".*part*"))
