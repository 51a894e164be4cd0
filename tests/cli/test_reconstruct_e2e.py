"""End to end: ``aacvp reconstruct`` on (a copy of) ``sample_data/synthetic_room`` with the
shipped weights, four neighbouring references at ``--max-size 320``, fusion included.

Skips when the shipped checkpoint is missing. The depth maps are checked for what the depth
stage guarantees (grid, finite, positive, inside the range); their accuracy depends on the
weights and is only printed (``-s``) while the shipped checkpoint is young (its model card).
Likewise an empty cloud from fusion, when the depth maps do not agree yet, is an expected
failure, not an error of the pipeline.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from aacvp_cli.cli.app import app
from aacvp_cli.data.gt_depth import read_gt_depth
from aacvp_cli.io.pfm import read_pfm
from aacvp_cli.network.checkpoint import DEFAULT_WEIGHTS

SAMPLE = Path(__file__).parents[2] / "sample_data" / "synthetic_room"
REFS = ["0000.jpg", "0001.jpg", "0002.jpg", "0003.jpg"]


def _half(gt: np.ndarray) -> np.ndarray:
    """Ground truth on the 2x smaller grid: mean of each 2x2 block (0 where one is 0)."""
    h, w = gt.shape[0] // 2, gt.shape[1] // 2
    blocks = gt[: 2 * h, : 2 * w].reshape(h, 2, w, 2)
    return np.where(blocks.min(axis=(1, 3)) > 0, blocks.mean(axis=(1, 3)), 0.0)


def _check_depth_maps(project: Path, out: Path) -> list[float]:
    """Depth-stage guarantees for every reference; returns the median relative errors."""
    views = {r["name"]: r for r in json.loads((out / "views.json").read_text())["references"]}
    errors = []
    for name in REFS:
        depth = read_pfm(out / "depth" / f"{name}.pfm")
        conf = read_pfm(out / "confidence" / f"{name}.pfm")
        gt = _half(read_gt_depth(project, name))
        assert depth.shape == conf.shape == gt.shape == (240, 320)
        assert np.all(np.isfinite(depth)) and np.all(depth[conf > 0] > 0)
        dmin, dmax = views[name]["depth_range"]
        valid = depth[depth > 0]
        assert valid.size and valid.min() >= 0.75 * dmin and valid.max() <= 1.25 * dmax
        both = (depth > 0) & (gt > 0)
        errors.append(float(np.median(np.abs(depth[both] - gt[both]) / gt[both])))
        assert (out / "preview" / f"{name}.png").is_file()
    return errors


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(),
                    reason=f"the shipped weights {DEFAULT_WEIGHTS} are not installed yet")
def test_reconstruct_sample_scene_end_to_end(tmp_path):
    project = tmp_path / "room"
    shutil.copytree(SAMPLE, project)
    fusion = importlib.util.find_spec("aacvp_cli.fusion.fuse") is not None
    args = ["reconstruct", str(project), "--refs", ",".join(REFS), "--max-size", "320",
            "--device", "cpu"]
    result = CliRunner().invoke(app, args if fusion else [*args, "--no-fuse"])
    out = project / "aacvp"
    run = json.loads((out / "run.json").read_text())
    assert run["summary"]["done"] == len(REFS) and run["summary"]["failed"] == 0, result.output
    errors = _check_depth_maps(project, out)
    print(f"median relative depth error per reference: {errors}")
    empty_cloud = result.exit_code == 2 and "No pixel passed" in result.stderr
    if empty_cloud:
        pytest.xfail(f"fusion found no consistent pixel with the shipped weights (median "
                     f"depth errors {errors}); see aacvp_cli/weights/MODEL_CARD.md")
    assert result.exit_code == 0, result.output
    if fusion:
        # The summary names the cloud (rich may wrap the long path: compare without spaces).
        assert (out / "scene.ply").is_file() and "scene.ply" in "".join(result.stderr.split())
