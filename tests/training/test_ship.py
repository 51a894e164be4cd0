"""``training.ship``: a training checkpoint becomes model-only weights, read once."""

from __future__ import annotations

import torch

from aacvp_cli.network.checkpoint import file_sha256, load_model, read_checkpoint, save_checkpoint
from aacvp_cli.training import ship as ship_module
from tests.inference.helpers import random_model


def test_ship_keeps_the_model_and_the_record_drops_the_optimizer(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    model = random_model(seed=2)
    source, out = tmp_path / "best.pt", tmp_path / "shipped.pt"
    extra = {"iteration": 7, "init_iterations": 1502, "metrics": {"abs_rel": 0.1},
             "train_config": {"lr": 1e-3}, "optimizer": {"state": {}, "param_groups": []}}
    save_checkpoint(source, model, extra)
    loads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: loads.append(a[0]) or real_load(*a, **k))
    record = ship_module.ship(source, out)
    assert loads == [source]
    monkeypatch.undo()
    assert record == {"iteration": 7, "init_iterations": 1502, "metrics": {"abs_rel": 0.1},
                      "sha256": file_sha256(out), "path": str(out)}
    shipped = read_checkpoint(out)
    assert "optimizer" not in shipped and shipped["train_config"] == {"lr": 1e-3}
    assert shipped["init_iterations"] == 1502  # a warm-started run keeps the total count
    expected = model.state_dict()
    for key, value in load_model(out).state_dict().items():
        assert torch.equal(value, expected[key]), key


def test_ship_keeps_a_weight_average_record(tmp_path):
    torch.set_num_threads(1)
    source, out = tmp_path / "soup.pt", tmp_path / "shipped.pt"
    extra = {"averaged": ["a.pt", "b.pt"], "average_weights": [0.5, 0.5],
             "averaged_sha256": ["1" * 64, "2" * 64], "init_iterations": 9167}
    save_checkpoint(source, random_model(seed=3), extra)
    ship_module.ship(source, out)
    shipped = read_checkpoint(out)
    assert {k: shipped[k] for k in extra} == extra
    assert shipped["iteration"] is None  # an average has no iteration of its own
