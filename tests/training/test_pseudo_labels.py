"""Self-training: a project's fused, filtered depth supervises it densely (pseudo-labels)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aacvp_cli.data.datasets import SampleConfig, load_scene_arrays, make_sample
from aacvp_cli.data.pseudo_labels import pseudo_label_arrays, pseudo_project_to_cache
from aacvp_cli.data.synthetic import generate_scene, write_colmap_project
from aacvp_cli.errors import InputError
from aacvp_cli.geometry.camera import resize_nearest
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import write_pfm
from aacvp_cli.training.losses import ground_truth_pyramid, multilevel_loss
from aacvp_cli.training.run import RealData, add_real_data

SIZE = (64, 48)


@pytest.fixture(scope="module")
def scene_and_project(tmp_path_factory):
    scene = generate_scene(5, 6, (128, 96))
    root = tmp_path_factory.mktemp("pseudo")
    return scene, write_colmap_project(scene, root / "project")


def _write_labels(scene_and_project, run, upsample: int = 1,
                  skip: tuple[int, ...] = ()) -> list[str]:
    """filtered/<name>.pfm from the exact depth (left half of view 0 rejected), ``upsample``
    times the image size by pixel repetition; views in ``skip`` get no file."""
    from aacvp_cli.scene.colmap import load_scene

    scene, project = scene_and_project
    names = [v.name for v in load_scene(project, out_dir=run).views]
    layout = OutputLayout(run)
    for view, name in enumerate(names):
        if view in skip:
            continue
        depth = scene.depths[view].astype(np.float32).copy()
        if view == 0:
            depth[:, : depth.shape[1] // 2] = 0.0
        depth = np.repeat(np.repeat(depth, upsample, 0), upsample, 1)
        path = layout.filtered_depth(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_pfm(path, depth)
    return names


def test_resize_nearest_inverts_pixel_repetition_and_samples_centres():
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    big = np.repeat(np.repeat(depth, 3, 0), 3, 1)
    assert np.array_equal(resize_nearest(big, 4, 3), depth)
    assert np.array_equal(resize_nearest(depth, 8, 6), np.repeat(np.repeat(depth, 2, 0), 2, 1))
    half = resize_nearest(np.arange(16, dtype=np.float32).reshape(4, 4), 2, 2)
    assert np.array_equal(half, np.array([[5.0, 7.0], [13.0, 15.0]]))  # centres 1.0 and 3.0


def test_pseudo_labels_are_the_fused_depth_on_the_same_images(scene_and_project, tmp_path):
    scene, project = scene_and_project
    run = tmp_path / "run"
    _write_labels(scene_and_project, run, upsample=2, skip=(5,))
    arrays = pseudo_label_arrays(project, run, tmp_path / "cache", SIZE)
    assert not bool(arrays["sparse_depth"])
    assert arrays["images"].shape[1:3] == (96, 128)
    for view in range(5):  # label maps of twice the size come back to the image's pixels
        expected = scene.depths[view].astype(np.float32).copy()
        if view == 0:
            expected[:, :64] = 0.0
        np.testing.assert_array_equal(arrays["depths"][view], expected)
    assert not arrays["depths"][5].any()  # no label file: no supervision
    assert 5 not in arrays["references"] and 0 in arrays["references"]


def test_pseudo_samples_are_dense_and_their_loss_grows_with_error(scene_and_project, tmp_path):
    run = tmp_path / "run"
    _write_labels(scene_and_project, run)
    path = pseudo_project_to_cache(scene_and_project[1], run, tmp_path / "real", SIZE)
    assert path.name == "pseudo_project.npz"
    assert pseudo_project_to_cache(scene_and_project[1], run, tmp_path / "real", SIZE) == path
    sample = make_sample(load_scene_arrays(path), SampleConfig(3, SIZE), np.random.default_rng(1))
    assert not bool(sample["sparse"]) and (sample["depth"] > 0).float().mean() > 0.3
    gt = ground_truth_pyramid(sample["depth"][None], sample["sparse"][None], 1)
    lo, hi = sample["depth_min"][None], sample["depth_max"][None]
    losses = []
    for error in (1.0, 1.03, 1.1):
        pred = [torch.where(g > 0, g * error, torch.ones_like(g)) for g in gt]
        losses.append(float(multilevel_loss(pred, gt, lo, hi, units="relative")[0]))
    assert losses[0] == 0.0 and 0 < losses[1] < losses[2]


def test_pseudo_labels_need_a_fused_run_and_pair_with_projects(scene_and_project, tmp_path):
    project = scene_and_project[1]
    with pytest.raises(InputError, match="--filtered-depth"):
        pseudo_label_arrays(project, tmp_path / "empty", tmp_path / "cache", SIZE)
    with pytest.raises(InputError, match="pairs with --project"):
        add_real_data(tmp_path / "cache", SIZE, RealData((project,), (tmp_path, tmp_path)))
    run = tmp_path / "run"
    _write_labels(scene_and_project, run)
    notes: list[str] = []
    add_real_data(tmp_path / "cache", SIZE, RealData((project,), (run,)), on_note=notes.append)
    assert (tmp_path / "cache" / "real" / "pseudo_project.npz").is_file()
    assert "fused depth" in notes[0]


def test_adapt_on_pseudo_labels_keeps_the_held_out_points_apart(scene_and_project, tmp_path):
    from aacvp_cli.training.adapt import AdaptConfig, adapt, prepare_project
    from tests.inference.helpers import random_checkpoint

    scene, project = scene_and_project
    labels = tmp_path / "labelled"
    _write_labels(scene_and_project, labels)
    base = dict(minutes=0.03, held_out=0.4, size=SIZE, val_every=2, precision="fp32")
    before = prepare_project(project, tmp_path / "a", AdaptConfig(**base))
    cfg = AdaptConfig(**base, pseudo_labels=str(labels))
    after = prepare_project(project, tmp_path / "b", cfg)
    sparse, dense = before.arrays, after.arrays
    # the same held-out points validate; the training depth is the labels, not the points
    assert (after.refs, after.held_points) == (before.refs, before.held_points)
    np.testing.assert_array_equal(dense["held_out_depths"], sparse["held_out_depths"])
    np.testing.assert_array_equal(dense["depths"][1], scene.depths[1].astype(np.float32))
    assert not bool(dense["sparse_depth"])
    result = adapt(project, tmp_path / "b", cfg, weights=random_checkpoint(tmp_path / "w.pt"))
    assert result.iterations > 0 and result.config["pseudo_labels"] == str(labels)
