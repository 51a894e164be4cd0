"""Real COLMAP projects without dense ground truth train on their sparse points."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aacvp_cli.data.datasets import SampleConfig, load_scene_arrays, make_sample
from aacvp_cli.data.sparse_projects import (
    held_out_split,
    sparse_depth_image,
    sparse_project_arrays,
    sparse_project_to_cache,
)
from aacvp_cli.data.synthetic import generate_scene, write_colmap_project
from aacvp_cli.errors import InputError
from aacvp_cli.training.losses import (
    ground_truth_pyramid,
    multilevel_loss,
    sparse_depth_pyramid,
)


@pytest.fixture(scope="module")
def scene_and_project(tmp_path_factory):
    scene = generate_scene(5, 6, (128, 96))
    root = tmp_path_factory.mktemp("sparse")
    return scene, write_colmap_project(scene, root / "project")


def test_sparse_depth_image_is_the_projected_z_and_keeps_the_nearest():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    pose = np.eye(4)
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0], [0.1, 0.05, 1.0], [0, 0, -1.0]])
    depth = sparse_depth_image(points, K, pose, 64, 48)
    assert depth[24, 32] == 2.0  # (32, 24) + 0.5 lands in pixel (32, 24); the nearer of two
    assert depth[29, 42] == 1.0  # u = 32 + 100 * 0.1 = 42, v = 24 + 5 = 29
    assert (depth > 0).sum() == 2  # the point behind the camera is not drawn


def test_sparse_depths_agree_with_the_exact_depth(scene_and_project, tmp_path):
    scene, project = scene_and_project
    arrays = sparse_project_arrays(project, tmp_path, (64, 48), upscale=2.0)
    assert bool(arrays["sparse_depth"]) and len(arrays["references"]) > 0
    assert arrays["images"].shape[1:3] == (96, 128)  # short side 2 x 48 = full size here
    rel = []
    for view, depth in enumerate(arrays["depths"]):
        rows, cols = np.nonzero(depth)
        truth = scene.depths[view][rows, cols]
        ok = truth > 0
        rel.append(np.abs(depth[rows, cols][ok] / truth[ok] - 1))
    rel = np.concatenate(rel)
    assert len(rel) > 200
    assert np.median(rel) < 0.01  # the points are noisy surface samples, not exact


def test_held_out_points_never_reach_the_training_depth(scene_and_project, tmp_path):
    _, project = scene_and_project
    full = sparse_project_arrays(project, tmp_path, (64, 48))
    n = len(full["points"])
    held = held_out_split(n, 0.3, seed=1)
    assert 0.2 * n < held.sum() < 0.4 * n
    split = sparse_project_arrays(project, tmp_path, (64, 48), held_out=held)
    for view in range(len(full["depths"])):
        only_held = sparse_depth_image(full["points"][held], full["K"][view],
                                       full["cam_from_world"][view], 128, 96)
        written = set(split["depths"][view][split["depths"][view] > 0].tolist())
        assert not written & set(only_held[only_held > 0].tolist())
    assert (split["depths"] > 0).sum() < (full["depths"] > 0).sum()
    with pytest.raises(InputError, match="no image has"):
        sparse_project_arrays(project, tmp_path, (64, 48), held_out=np.ones(n, bool))


def test_sparse_samples_and_their_loss(scene_and_project, tmp_path):
    _, project = scene_and_project
    path = sparse_project_to_cache(project, tmp_path, (64, 48))
    assert sparse_project_to_cache(project, tmp_path, (64, 48)) == path  # converted once
    arrays = load_scene_arrays(path)
    sample = make_sample(arrays, SampleConfig(3, (64, 48)), np.random.default_rng(0))
    assert bool(sample["sparse"]) and sample["depth"].shape == (48, 64)
    depth = sample["depth"][None]
    gt = ground_truth_pyramid(depth, torch.tensor([True]), 1)
    assert torch.equal(gt[1], sparse_depth_pyramid(depth, 1)[1])
    assert (gt[1] > 0).sum() >= (depth > 0).sum() / 4  # a point keeps its block alive
    lo, hi = sample["depth_min"][None], sample["depth_max"][None]
    losses = []
    for error in (1.0, 1.03, 1.1):
        pred = [torch.where(g > 0, g * error, torch.full_like(g, 1.0)) for g in gt]
        loss, _ = multilevel_loss(pred, gt, lo, hi, units="relative")
        losses.append(float(loss))
    assert losses[0] == 0.0 and 0 < losses[1] < losses[2]


def test_sparse_block_mean_ignores_empty_pixels():
    depth = torch.zeros(1, 4, 4)
    depth[0, 0, 0], depth[0, 1, 1], depth[0, 3, 2] = 2.0, 4.0, 5.0
    coarse = sparse_depth_pyramid(depth, 1)[1]
    assert torch.equal(coarse, torch.tensor([[[3.0, 0.0], [0.0, 5.0]]]))


def test_training_steps_draw_real_batches_by_share(scene_and_project, tmp_path):
    from aacvp_cli.data.datasets import cache_scene
    from aacvp_cli.training.train import TrainConfig, Trainer, real_cache

    _, project = scene_and_project
    cache = tmp_path / "cache"
    cache_scene(cache, 7, 4, (64, 48))
    sparse_project_to_cache(project, real_cache(cache), (64, 48))
    cfg = TrainConfig(out_dir=tmp_path / "run", cache_dir=cache, batch_size=1, size=(64, 48),
                      precision="fp32", real_share=1.0)
    trainer = Trainer(cfg)
    assert trainer.refresh_scenes() == 1 and len(trainer.real_paths) == 1  # not a synthetic
    info = trainer.step()
    assert np.isfinite(info["loss"]) and trainer.iteration == 1
    assert list(trainer._real_arrays) == trainer.real_paths  # the batch came from the project
    photometric = Trainer(TrainConfig(**{**cfg.__dict__, "photometric": 1.0,
                                         "out_dir": tmp_path / "photo"}))
    photometric.refresh_scenes()
    assert np.isfinite(photometric.step()["loss"])
    with pytest.raises(InputError, match="real-share"):
        TrainConfig(out_dir=tmp_path, cache_dir=cache, real_share=1.5)
