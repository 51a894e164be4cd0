"""``evaluate_depth``: folder layouts, PNG ground truth, resampling, views.json K, --min-conf."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from aacvp_cli.errors import InputError
from aacvp_cli.evaluation.depth import evaluate_depth
from aacvp_cli.evaluation.maps import collect_maps, pixel_map, resample_nearest
from aacvp_cli.io.colmap_dense import write_depth_map
from aacvp_cli.io.pfm import write_pfm
from aacvp_cli.io.views_json import ReferenceEntry, ViewsFile, write_views_json

NAMES = ["a.jpg", "sub/b.jpg", "c.jpg"]


def _plane(width=32, height=24, slope=0.01):
    u = np.arange(width) + 0.5
    return np.broadcast_to(2.0 + slope * u, (height, width)).astype(np.float32).copy()


def _write_gt_png(folder, name, depth, scale=1e-3):
    path = folder / f"{name}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.round(depth / scale).astype(np.uint16))


@pytest.fixture
def gt_dir(tmp_path):
    gt = tmp_path / "gt"
    for name in NAMES:
        write_pfm(gt / f"{name}.pfm", _plane())
    return gt


def test_self_is_perfect_and_missing_file_counts(tmp_path, gt_dir):
    run = tmp_path / "run"
    for name in NAMES[:2]:
        write_pfm(run / "depth" / f"{name}.pfm", _plane())
    report = evaluate_depth(run, gt_dir)
    overall = report.overall.summary()
    assert overall["abs_rel"] == 0 and overall["completeness"] == pytest.approx(2 / 3)
    statuses = {i.name: i.status for i in report.images}
    assert statuses == {"a.jpg": "ok", "sub/b.jpg": "ok", "c.jpg": "missing"}


def test_constant_scale_on_png_ground_truth_with_scale_file(tmp_path):
    gt_dir = tmp_path / "proj" / "gt_depth"
    truth = np.round(_plane() * 1000) / 1000  # exactly representable in mm
    for name in NAMES:
        _write_gt_png(gt_dir, name, truth, 1e-3)
    (gt_dir / "depth_scale.json").write_text(json.dumps({"scale": 1e-3}))
    for name in NAMES:
        write_pfm(tmp_path / "pfms" / f"{name}.pfm", truth * 1.1)
    for gt in (gt_dir, tmp_path / "proj"):  # the folder or the project holding gt_depth/
        overall = evaluate_depth(tmp_path / "pfms", gt).overall.summary()
        assert overall["abs_rel"] == pytest.approx(0.1, rel=1e-5)
    (gt_dir / "depth_scale.json").unlink()
    overall = evaluate_depth(tmp_path / "pfms", gt_dir, gt_scale=1000).overall.summary()
    assert overall["abs_rel"] == pytest.approx(0.1, rel=1e-5)
    with pytest.raises(InputError, match="--gt-scale"):
        evaluate_depth(tmp_path / "pfms", gt_dir)


def test_colmap_bin_maps_prefer_geometric(tmp_path, gt_dir):
    maps = tmp_path / "ws" / "stereo" / "depth_maps"
    for name in NAMES:
        write_depth_map(maps / f"{name}.geometric.bin", _plane())
        write_depth_map(maps / f"{name}.photometric.bin", _plane() * 2)
    assert set(collect_maps(tmp_path / "ws")) == set(NAMES)
    assert evaluate_depth(tmp_path / "ws", gt_dir).overall.summary()["abs_rel"] == 0


def test_pixel_map_nearest_centres():
    cols, rows = pixel_map((16, 12), (32, 24))
    assert cols.tolist() == [c // 2 for c in range(32)] and rows.max() == 11
    half = resample_nearest(np.arange(4, dtype=np.float32).reshape(1, 4), (2, 1))
    assert half.tolist() == [[1.0, 3.0]]  # centres 0.5*2=1 and 1.5*2=3


def test_smaller_prediction_resampled_through_views_json(tmp_path):
    width, height = 32, 24
    gt = tmp_path / "gt"
    truth = np.full((height, width), 2.0, np.float32)
    truth[:, 16:] = 4.0
    write_pfm(gt / "a.jpg.pfm", truth)
    run = tmp_path / "run"
    pred = np.full((height // 2, width // 2), 2.0, np.float32)
    pred[:, 8:] = 4.0
    write_pfm(run / "depth" / "a.jpg.pfm", pred)
    K = np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    Kp = K.copy()
    Kp[:2] *= 0.5
    entry = ReferenceEntry("a.jpg", 1, K, width, height, [], (1.0, 5.0),
                           extra={"processed": {"width": 16, "height": 12, "K": Kp.tolist()}})
    write_views_json(run / "views.json", ViewsFile([entry]))
    report = evaluate_depth(run, gt)
    assert report.images[0].pred_size == (16, 12)
    assert report.overall.summary()["abs_rel"] == 0  # the step is on a pixel boundary


def test_min_conf_drops_low_confidence_pixels(tmp_path, gt_dir):
    run = tmp_path / "run"
    for name in NAMES:
        write_pfm(run / "depth" / f"{name}.pfm", _plane())
        conf = np.ones((24, 32), np.float32)
        conf[:6] = 0.2
        write_pfm(run / "confidence" / f"{name}.pfm", conf)
    summary = evaluate_depth(run, gt_dir, min_conf=0.5).overall.summary()
    assert summary["completeness"] == pytest.approx(0.75) and summary["abs_rel"] == 0
    with pytest.raises(InputError, match="confidence"):
        evaluate_depth(gt_dir, gt_dir, min_conf=0.5)


def test_no_matching_names_is_an_input_error(tmp_path, gt_dir):
    write_pfm(tmp_path / "other" / "zzz.pfm", _plane())
    with pytest.raises(InputError, match="None of the"):
        evaluate_depth(tmp_path / "other", gt_dir)
    with pytest.raises(InputError, match="No depth maps"):
        (tmp_path / "empty").mkdir()
        evaluate_depth(tmp_path / "empty", gt_dir)


def test_swapped_run_and_ground_truth_folders_say_so(tmp_path):
    project, run = tmp_path / "project", tmp_path / "run"
    write_pfm(project / "gt_depth" / "a.jpg.pfm", _plane())
    write_pfm(run / "depth" / "a.jpg.pfm", _plane())
    assert evaluate_depth(run, project).overall.summary()["abs_rel"] < 1e-3  # the right order
    with pytest.raises(InputError, match="look swapped.*eval depth .*run .*project"):
        evaluate_depth(project, run)
