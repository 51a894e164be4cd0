"""best.pt follows the validation loss; resuming continues the count and re-judges old bests."""

import csv

import torch

from aacvp_cli.training.train import BEST_KEY, TrainConfig, Trainer, train


def _config(tmp_path, iterations):
    return TrainConfig(
        out_dir=tmp_path / "run", cache_dir=tmp_path / "cache", iterations=iterations,
        batch_size=1, size=(32, 24), scene_views=3, val_every=1, val_scenes=1, train_scenes=2,
        checkpoint_minutes=100, precision="fp32",
    )


def test_best_checkpoint_is_the_lowest_validation_loss_and_resume_continues(tmp_path):
    train(_config(tmp_path, 2), min_scenes=2)
    with open(tmp_path / "run" / "train_log.csv") as handle:
        val = [float(r["loss"]) for r in csv.DictReader(handle) if r["kind"] == "val"]
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
    assert BEST_KEY == "loss" and best["best_key"] == "loss"
    assert best["best"] == min(val) and best["metrics"]["loss"] == min(val)

    resumed = Trainer(_config(tmp_path, 3), resume=True)
    assert resumed.iteration == 2 and resumed.best == min(val)

    # A checkpoint whose best was judged by another metric (AbsRel) is re-judged from scratch.
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    last.pop("best_key")
    last["best"] = 0.001
    torch.save(last, tmp_path / "run" / "last.pt")
    assert Trainer(_config(tmp_path, 3), resume=True).best == float("inf")
