"""``reconstruct --ray``: the depth stage on a local 2-worker Ray gives the single-process maps,
resumes what a lost worker left undone, and says how to install Ray when it is missing."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from aacvp_cli.config import InferenceConfig
from aacvp_cli.errors import InputError
from aacvp_cli.io.pfm import read_pfm
from aacvp_cli.pipeline import reconstruct
from tests.cli.helpers import assert_input_error, run

ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'aacvp[ray]'")
pytestmark = pytest.mark.ray

CONFIG = InferenceConfig(device="cpu", threads=1, precision="fp32")


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module (startup costs seconds)."""
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    from aacvp_cli.data.synthetic import generate_scene, write_colmap_project

    scene = generate_scene(5, 5, (96, 72))
    return write_colmap_project(scene, tmp_path_factory.mktemp("ray") / "project")


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from tests.inference.helpers import random_checkpoint

    return random_checkpoint(tmp_path_factory.mktemp("w") / "random.pt")


@pytest.fixture(scope="module")
def single(project, weights, tmp_path_factory):
    out = tmp_path_factory.mktemp("single")
    reconstruct(project, out, weights=weights, config=CONFIG, fuse_cloud=False)
    return out


def _maps(out):
    return {p.name: read_pfm(p) for p in sorted((out / "depth").glob("*.pfm"))}


def test_ray_depth_maps_equal_the_single_process_ones(local_ray, project, weights, single,
                                                      tmp_path):
    from aacvp_cli.distributed.ray_depth import RayOptions

    result = reconstruct(project, tmp_path, weights=weights, config=CONFIG, fuse_cloud=False,
                         cluster=RayOptions(workers=2))
    assert len(result.depth.done) == 5 and not result.depth.failed
    ours, theirs = _maps(tmp_path), _maps(single)
    assert ours.keys() == theirs.keys() and len(ours) == 5
    for name in ours:
        assert np.allclose(ours[name], theirs[name], rtol=1e-5, atol=1e-6), name
    record = json.loads((tmp_path / "run.json").read_text())
    cluster = record["summary"]["cluster"]
    assert cluster["workers"] == 2 and sum(cluster["references_per_worker"].values()) == 5
    assert set(record["references"]) == {n[: -len(".pfm")] for n in ours}


def test_a_reference_a_lost_worker_left_is_redone_on_rerun(local_ray, project, weights,
                                                           tmp_path):
    from aacvp_cli.distributed.ray_depth import RayOptions

    reconstruct(project, tmp_path, weights=weights, config=CONFIG, fuse_cloud=False,
                cluster=RayOptions(workers=2))
    record = json.loads((tmp_path / "run.json").read_text())
    lost = sorted(record["references"])[2]
    del record["references"][lost]  # the worker died before its result reached the driver
    (tmp_path / "run.json").write_text(json.dumps(record))
    again = reconstruct(project, tmp_path, weights=weights, config=CONFIG, fuse_cloud=False,
                        cluster=RayOptions(workers=2))
    assert again.depth.done == [lost] and len(again.depth.skipped) == 4


def test_missing_ray_is_one_line_with_the_install_command(monkeypatch, project, tmp_path):
    from aacvp_cli.distributed.ray_depth import require_ray

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(InputError, match=r"pip install 'aacvp\[ray\]'"):
        require_ray()
    assert_input_error(run("reconstruct", project, "--run", tmp_path, "--ray"),
                       "pip install 'aacvp[ray]'")


def test_fusion_by_clusters_on_ray_matches_single_fusion(local_ray, gt, tmp_path):
    import shutil

    from aacvp_cli.config import FusionConfig
    from aacvp_cli.distributed.ray_depth import RayOptions
    from aacvp_cli.fusion.fuse import run_fusion
    from aacvp_cli.io.ply import read_ply
    from aacvp_cli.pipeline import fuse

    project = shutil.copytree(gt.project, tmp_path / "project")
    config = FusionConfig(preview=False)
    single = run_fusion(project, project / "aacvp", config, cloud=tmp_path / "single.ply")
    merged = fuse(project, project / "aacvp", config, cloud=tmp_path / "ray.ply",
                  cluster=RayOptions(workers=2))
    assert abs(merged.num_points - single.num_points) <= 0.01 * single.num_points
    assert len(read_ply(merged.cloud)) == merged.num_points
    result = run("fuse", project, "--ply", tmp_path / "cli.ply", "--ray", "--workers", "2",
                 "--no-preview")
    assert result.exit_code == 0, result.output
    assert len(read_ply(tmp_path / "cli.ply")) == merged.num_points


def test_a_worker_that_cannot_see_the_run_fails_each_reference_with_the_reason(tmp_path):
    """The actor's own logic, in this process: no hang, one clear sentence per reference."""
    from aacvp_cli.distributed.ray_depth import DepthWorker

    worker = DepthWorker(str(tmp_path / "nowhere"), str(tmp_path / "nowhere" / "images"),
                         str(tmp_path / "run"), str(tmp_path / "w.pt"), CONFIG, 1, "hash", {})
    rows = [json.loads(r) for r in worker({"refs": [json.dumps([0, 1])]})["result"]]
    assert [r["index"] for r in rows] == [0, 1]
    assert all(r["status"] == "failed" and "storage every worker sees" in r["message"]
               for r in rows)
