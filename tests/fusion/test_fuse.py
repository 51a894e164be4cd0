"""run_fusion on exact depth maps of synthetic scenes: accuracy, corruption, duplicates, outputs."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil

import cv2
import numpy as np
import pytest

from aacvp_cli.config import FusionConfig
from aacvp_cli.errors import InputError
from aacvp_cli.fusion.fuse import run_fusion
from aacvp_cli.io.pfm import read_pfm, write_pfm
from aacvp_cli.io.ply import read_ply
from tests.fusion.scenes import GtRun, gt_run, surface_distance

CONFIG = FusionConfig()


@pytest.fixture()
def run(gt, tmp_path) -> GtRun:
    """A private copy of the shared `gt` project (tests may damage its depth maps)."""
    project = shutil.copytree(gt.project, tmp_path / "project")
    return GtRun(project, project / "aacvp", gt.scene, gt.depths)


@pytest.fixture(scope="module")
def fused(gt, tmp_path_factory):
    out = tmp_path_factory.mktemp("fused")
    result = run_fusion(gt.project, gt.out, CONFIG, cloud=out / "scene.ply")
    return result, read_ply(result.cloud)


def within(run: GtRun, xyz: np.ndarray, share: float = 1e-3) -> tuple[float, float]:
    """(share of points whose distance to the true surface is known, share of those within
    ``share`` of the scene size)."""
    dist = surface_distance(run.scene, xyz)
    known = np.isfinite(dist)
    return float(known.mean()), float(np.mean(dist[known] <= share * run.size))


def test_points_lie_on_the_true_surface(gt, fused):
    result, cloud = fused
    assert result.num_points == len(cloud) > 5000
    known, close = within(gt, cloud.xyz)
    assert known > 0.95 and close > 0.99, (known, close)
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-4)
    low, high = result.bbox
    assert np.allclose(low, cloud.xyz.min(0)) and np.allclose(high, cloud.xyz.max(0))


def test_each_surface_is_emitted_once(fused):
    result, cloud = fused
    assert len(cloud) < 0.3 * result.input_pixels
    assert result.stats.seeds < result.input_pixels  # marked pixels were skipped as seeds
    # Practically no two points fall in the same tiny voxel (1e-4 of the scene size).
    voxel = 1e-4 * float(np.linalg.norm(cloud.xyz.max(0) - cloud.xyz.min(0)))
    keys = np.unique(np.floor(cloud.xyz / voxel).astype(np.int64), axis=0)
    assert len(keys) > 0.97 * len(cloud)


def test_masks_and_preview(gt, fused):
    result, _ = fused
    for name in result.fused:
        mask = cv2.imread(str(gt.layout.mask(name)), cv2.IMREAD_GRAYSCALE)
        assert mask.shape == (120, 160) and set(np.unique(mask)) <= {0, 255}
        assert (mask > 0).mean() > 0.1
    preview = cv2.imread(str(result.preview))
    assert preview.shape == (120, 320, 3)  # the photo beside the render


def test_a_corrupted_region_is_rejected(run, fused):
    name = run.scene.names[2]
    before = cv2.imread(str(run.layout.mask(name)), cv2.IMREAD_GRAYSCALE) > 0
    rows, cols = slice(30, 90), slice(40, 120)
    assert before[rows, cols].mean() > 0.2  # the region was fused before it was damaged
    depth = read_pfm(run.layout.depth(name))
    depth[rows, cols] *= 1.05
    write_pfm(run.layout.depth(name), depth)
    result = run_fusion(run.project, run.out, CONFIG)
    after = cv2.imread(str(run.layout.mask(name)), cv2.IMREAD_GRAYSCALE) > 0
    assert after[rows, cols].mean() < 0.01
    known, close = within(run, read_ply(result.cloud).xyz)
    assert known > 0.95 and close > 0.99


def test_processed_grid_of_views_json(tmp_path):
    run = gt_run(tmp_path, seed=5, num_views=5, half=True)
    result = run_fusion(run.project, run.out, dataclasses.replace(CONFIG, filtered_depth=True))
    known, close = within(run, read_ply(result.cloud).xyz)
    assert known > 0.9 and close > 0.99, (known, close)  # measured at the full image size
    name = run.scene.names[0]
    mask = cv2.imread(str(run.layout.mask(name)), cv2.IMREAD_GRAYSCALE) > 0
    filtered = read_pfm(run.layout.filtered_depth(name))
    assert mask.shape == filtered.shape == (60, 80)
    assert np.array_equal(filtered > 0, mask)
    assert np.allclose(filtered[mask], run.depths[0][mask])
    write_pfm(run.layout.depth(name), np.ones((120, 160), np.float32))  # full size: wrong
    with pytest.raises(InputError, match=r"is 160x120 but views.json gives 80x60"):
        run_fusion(run.project, run.out, CONFIG)


def test_missing_depth_maps_are_named_and_the_rest_fused(run, caplog):
    name = run.scene.names[4]
    run.layout.depth(name).unlink()
    with caplog.at_level(logging.WARNING, logger="aacvp_cli"):
        result = run_fusion(run.project, run.out, CONFIG)
    assert result.missing == [name] and name not in result.fused and len(result.fused) == 5
    assert any(name in r.getMessage() and "No depth map" in r.getMessage()
               for r in caplog.records)


def test_nan_and_negative_values_count_as_no_depth(run, caplog):
    name = run.scene.names[1]
    depth = read_pfm(run.layout.depth(name))
    depth[:20] = np.nan
    depth[20:40] = -1.0
    write_pfm(run.layout.depth(name), depth)
    with caplog.at_level(logging.WARNING, logger="aacvp_cli"):
        run_fusion(run.project, run.out, CONFIG)
    assert any("NaN" in r.getMessage() and name in r.getMessage() for r in caplog.records)
    mask = cv2.imread(str(run.layout.mask(name)), cv2.IMREAD_GRAYSCALE)
    assert not mask[:40].any() and mask[40:].any()


def test_size_mismatch_with_views_json(run):
    name = run.scene.names[0]
    write_pfm(run.layout.confidence(name), np.ones((60, 80), np.float32))
    with pytest.raises(InputError, match=r"80x60 but its camera \(views.json has no "
                       r"processed grid\) gives 160x120"):
        run_fusion(run.project, run.out, CONFIG)


@pytest.mark.parametrize(("change", "fragment"), [
    ({"min_conf": 2.0}, "--min-conf 2 removed every pixel (the highest confidence is 1); try "
                        "--min-conf 0.5"),
    ({"max_reproj": 1e-4}, "--max-reproj"),
    ({"max_depth_diff": 1e-9}, "--max-depth-diff"),
])
def test_empty_result_names_the_threshold(gt, tmp_path, change, fragment):
    config = dataclasses.replace(CONFIG, **change)
    with pytest.raises(InputError, match="try") as info:
        run_fusion(gt.project, gt.out, config, cloud=tmp_path / "empty.ply")
    assert fragment in str(info.value)
    assert not (tmp_path / "empty.ply").exists()


def test_min_views_is_lowered_for_small_projects(run, caplog):
    for name in run.scene.names[3:]:
        run.layout.depth(name).unlink()
    with caplog.at_level(logging.WARNING, logger="aacvp_cli"):
        result = run_fusion(run.project, run.out, CONFIG)
    assert result.min_views == 2 and result.num_points > 0
    assert any("--min-views lowered from 3 to 2" in r.getMessage() for r in caplog.records)


def test_mask_dir_voxel_and_refs(run, tmp_path, fused):
    masks = tmp_path / "masks"
    for name in run.scene.names:
        mask = np.full((120, 160), 255, np.uint8)
        mask[:, :80] = 0
        masks.mkdir(exist_ok=True)
        cv2.imwrite(str(masks / f"{name}.png"), mask)
    config = dataclasses.replace(CONFIG, mask_dir=str(masks), voxel=0.002 * run.size)
    result = run_fusion(run.project, run.out, config, refs=[run.scene.names[0], "2"])
    assert result.fused == [run.scene.names[0], run.scene.names[1]]  # image id 2 = 0001.png
    kept = cv2.imread(str(run.layout.mask(run.scene.names[0])), cv2.IMREAD_GRAYSCALE)
    assert not kept[:, :80].any()
    cloud = read_ply(result.cloud)
    assert 0 < len(cloud) < fused[0].num_points / 2
    keys = np.floor(cloud.xyz / config.voxel).astype(np.int64)
    assert len(np.unique(keys, axis=0)) > 0.9 * len(cloud)  # about one point per voxel
    assert not list(result.cloud.parent.glob(".*raw*"))  # the temporary cloud is gone


def test_run_json_gets_a_fusion_section_only_when_it_exists(run):
    run_fusion(run.project, run.out, CONFIG)
    assert not run.layout.run_json.exists()
    run.layout.run_json.write_text(json.dumps({"format": "aacvp-run", "references": {}}))
    result = run_fusion(run.project, run.out, CONFIG)
    data = json.loads(run.layout.run_json.read_text())
    assert data["references"] == {} and data["fusion"]["points"] == result.num_points
    assert data["fusion"]["config"]["max_reproj"] == 1.0


def test_bad_options(gt, tmp_path):
    bad = [({"max_reproj": 0.0}, "--max-reproj"), ({"min_views": 0}, "--min-views"),
           ({"num_neighbours": 2}, "--num-neighbours 2 is below --min-views 3"),
           ({"mask_dir": str(tmp_path / "none")}, "--mask-dir"),
           ({"max_depth_diff": 1.0}, "--max-depth-diff")]
    for change, fragment in bad:
        with pytest.raises(InputError, match=fragment):
            run_fusion(gt.project, gt.out, dataclasses.replace(CONFIG, **change))
    with pytest.raises(InputError, match="does not exist"):
        run_fusion(gt.project, gt.out, CONFIG, cloud=tmp_path / "no" / "scene.ply")
    with pytest.raises(InputError, match="must be a .ply"):
        run_fusion(gt.project, gt.out, CONFIG, cloud=tmp_path / "scene.xyz")


def test_depth_maps_from_other_settings_are_named(run, caplog, tmp_path):
    names = sorted(p.name[: -len(".pfm")] for p in (run.out / "depth").glob("*.pfm"))
    records = {name: {"config_hash": "new"} for name in names}
    records[names[1]] = {"config_hash": "old"}  # made by an earlier run with other weights
    del records[names[2]]  # on disk but never recorded
    (run.out / "run.json").write_text(json.dumps(
        {"format": "aacvp-run", "config_hash": "new", "references": records}))
    with caplog.at_level(logging.WARNING, logger="aacvp_cli"):
        run_fusion(run.project, run.out, CONFIG, cloud=tmp_path / "a.ply")
    messages = [r.getMessage() for r in caplog.records]
    stale = [m for m in messages if "not made with the settings" in m]
    assert len(stale) == 1 and f"2 of {len(names)}" in stale[0]
    assert names[1] in stale[0] and names[2] in stale[0] and names[0] not in stale[0]

    caplog.clear()
    records[names[1]] = records[names[2]] = {"config_hash": "new"}
    (run.out / "run.json").write_text(json.dumps(
        {"format": "aacvp-run", "config_hash": "new", "references": records}))
    with caplog.at_level(logging.WARNING, logger="aacvp_cli"):
        run_fusion(run.project, run.out, CONFIG, cloud=tmp_path / "b.ply")
    assert not any("not made with the settings" in r.getMessage() for r in caplog.records)


def _seen_by(run: GtRun, xyz: np.ndarray, view: int, tolerance: float = 0.01) -> np.ndarray:
    """Whether each point projects inside ``view`` onto its exact depth map (within
    ``tolerance`` relative depth). Convention: COLMAP pixels."""
    from aacvp_cli.geometry.camera import world_to_pixels

    uv, z = world_to_pixels(xyz.astype(np.float64), run.scene.K[view],
                            run.scene.cam_from_world[view])
    height, width = run.depths[view].shape
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & \
        (uv[:, 1] < height)
    cols = np.clip(uv[:, 0], 0, width - 1).astype(int)
    rows = np.clip(uv[:, 1], 0, height - 1).astype(int)
    depth = run.depths[view][rows, cols]
    return inside & (np.abs(depth - z) <= tolerance * z)


def test_visibility_file_lists_images_that_see_each_point(gt, fused, tmp_path):
    from aacvp_cli.fusion.cloud import voxel_groups
    from aacvp_cli.io.vis import read_vis, vis_path

    result, cloud = fused
    rows = read_vis(vis_path(result.cloud))
    assert len(rows) == len(cloud)
    assert all(len(r) >= 1 + result.min_views for r in rows)  # the reference + agreeing ones
    sample = np.arange(0, len(cloud), max(1, len(cloud) // 2000))
    seen = np.stack([_seen_by(gt, cloud.xyz[sample], v) for v in range(len(gt.scene.names))])
    listed = [(k, int(i)) for k, point in enumerate(sample) for i in rows[point]]
    share = np.mean([seen[i, k] for k, i in listed])
    assert share > 0.97, share
    # voxel downsampling unions the images of the merged points
    config = dataclasses.replace(CONFIG, voxel=0.01 * gt.size)
    coarse = run_fusion(gt.project, gt.out, config, cloud=tmp_path / "coarse.ply")
    merged = read_vis(vis_path(coarse.cloud))
    assert len(merged) == coarse.num_points and not list(tmp_path.glob(".*raw*"))
    groups, count = voxel_groups(cloud.xyz, config.voxel)  # the same cloud before merging
    assert count == len(merged)
    assert all(set(rows[k].tolist()) <= set(merged[g].tolist()) for k, g in enumerate(groups))
