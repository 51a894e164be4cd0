"""Distilling the light feature extractor: the layout round-trips through checkpoints, the
distillation fits the teacher's features on held-out crops, keeps every other weight, and
resumes."""

import numpy as np
import pytest
import torch

from aacvp_cli.config import FEATURE_LAYOUTS, NetworkConfig
from aacvp_cli.errors import InputError
from aacvp_cli.network.checkpoint import load_model, read_checkpoint, save_checkpoint
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.training.distill import (
    DistillConfig,
    best_path,
    cache_files,
    distill_features,
    held_out_crops,
    main,
    validate,
)


def _scene(path, rng, views=3, size=(48, 64)):
    """A cached scene's images: smooth random colour fields with some edges, uint8."""
    base = rng.random((views, size[0] // 8, size[1] // 8, 3))
    images = np.kron(base, np.ones((1, 8, 8, 1)))  # blocks: edges at every 8 pixels
    images += 0.1 * rng.random(images.shape)
    np.savez(path, images=(255 * images / images.max()).astype(np.uint8))


@pytest.fixture
def cache(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "cache" / "val").mkdir(parents=True)
    for i in range(3):
        _scene(tmp_path / "cache" / f"scene_{i:06d}.npz", rng)
    for i in range(2):
        _scene(tmp_path / "cache" / "val" / f"scene_{1_000_000 + i}.npz", rng)
    return tmp_path / "cache"


def held_out_of(teacher_path, cache, cfg):
    """The held-out crops and the teacher's features of them, as the distillation scores."""
    return held_out_crops(load_model(teacher_path).eval(), cache_files(cache)[1], cfg)


@pytest.fixture
def teacher(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "teacher.pt"
    save_checkpoint(path, AACVPMVSNet(NetworkConfig()))
    return path


def test_the_light_layout_round_trips_and_older_files_read_as_the_paper_layout(tmp_path):
    light = AACVPMVSNet(NetworkConfig(feature_layout="light"))
    convs = [m for m in light.features.convs if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == list(FEATURE_LAYOUTS["light"][1:])
    save_checkpoint(tmp_path / "light.pt", light)
    assert load_model(tmp_path / "light.pt").config.feature_layout == "light"
    payload = read_checkpoint(tmp_path / "light.pt")
    paper = AACVPMVSNet(NetworkConfig())
    payload["config"].pop("feature_layout")
    payload["state_dict"] = paper.state_dict()
    torch.save(payload, tmp_path / "old.pt")
    assert load_model(tmp_path / "old.pt").config.feature_layout == "paper"
    with pytest.raises(ValueError, match="feature_layout"):
        NetworkConfig(feature_layout="tiny")


def test_distillation_fits_held_out_features_and_keeps_the_other_weights(tmp_path, cache,
                                                                         teacher):
    cfg = DistillConfig(iterations=60, batch_size=2, crop=(48, 32), levels=1, lr=3e-3,
                        precision="fp32", val_scenes=2, val_every=20)
    out = tmp_path / "light.pt"
    record = distill_features(teacher, cache, out, cfg)
    start, end = record["val"][0][1], record["val"][-1][1]
    assert end < 0.6 * start, record["val"]
    scores = [value for _, value in record["val"]]
    assert len(scores) >= 3  # the start, every val_every steps, the end
    assert record["best"][1] == min(scores)
    best = load_model(best_path(out))
    assert validate(best, held_out_of(teacher, cache, cfg), cfg.levels) == \
        pytest.approx(record["best"][1], rel=1e-5)
    student, original = load_model(out), load_model(teacher)
    assert student.config.feature_layout == "light"
    kept = {k: v for k, v in original.state_dict().items() if not k.startswith("features.")}
    for key, value in kept.items():
        assert torch.equal(student.state_dict()[key], value), key

    resumed = distill_features(teacher, cache, out, DistillConfig(**{**cfg.__dict__,
                                                                     "iterations": 65}),
                               resume=True)
    assert resumed["iterations"] == 65 and len(resumed["losses"]) == 65
    assert resumed["val"][0][1] == start  # the record goes on, not anew


def test_a_light_teacher_and_an_empty_cache_are_one_sentence(tmp_path, cache, teacher, capsys):
    light = tmp_path / "light_teacher.pt"
    save_checkpoint(light, AACVPMVSNet(NetworkConfig(feature_layout="light")))
    with pytest.raises(InputError, match="paper-layout"):
        distill_features(light, cache, tmp_path / "o.pt", DistillConfig(iterations=1))
    (tmp_path / "empty").mkdir()
    code = main([str(tmp_path / "o.pt"), "--teacher", str(teacher), "--cache",
                 str(tmp_path / "empty"), "--iterations", "1"])
    assert code == 2 and "No training scenes" in capsys.readouterr().err


def test_a_bad_crop_is_an_argument_error_naming_it(tmp_path, cache, teacher, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / "o.pt"), "--teacher", str(teacher), "--cache", str(cache),
              "--crop", "256"])
    assert exit_info.value.code == 2
    assert "--crop must be WIDTHxHEIGHT" in capsys.readouterr().err
    assert not (tmp_path / "o.pt").exists()
