"""best.pt follows the validation loss; resuming continues the count and re-judges old bests."""

import csv
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from aacvp_cli.config import NetworkConfig
from aacvp_cli.errors import AacvpError, InputError
from aacvp_cli.network.checkpoint import load_model, save_checkpoint
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.training.ship import ship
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


def test_init_starts_a_new_run_from_weights_with_a_fresh_optimizer(tmp_path):
    train(_config(tmp_path, 2), min_scenes=2)
    weights = tmp_path / "shipped.pt"
    ship(tmp_path / "run" / "last.pt", weights)
    cfg = TrainConfig(**{**_config(tmp_path, 3).__dict__, "out_dir": tmp_path / "warm",
                         "init_weights": weights})
    warm = Trainer(cfg)
    assert warm.iteration == 0 and warm.init_iterations == 2  # the count before this run
    assert warm.optimizer.state_dict()["state"] == {}
    source = load_model(weights).state_dict()
    for key, value in warm.model.state_dict().items():
        assert torch.equal(value, source[key]), key
    train(cfg, min_scenes=2)  # the total count travels with the new run's checkpoints
    assert torch.load(tmp_path / "warm" / "last.pt", weights_only=False)["init_iterations"] == 2
    assert Trainer(cfg, resume=True).init_iterations == 2


def test_init_with_weights_of_another_network_is_refused(tmp_path):
    other = NetworkConfig(**{**NetworkConfig().to_dict(), "groups": 8})
    save_checkpoint(tmp_path / "other.pt", AACVPMVSNet(other))
    cfg = TrainConfig(**{**_config(tmp_path, 1).__dict__, "init_weights": tmp_path / "other.pt"})
    with pytest.raises(InputError, match="cannot start this run"):
        Trainer(cfg)


def test_training_stops_when_every_step_is_skipped(tmp_path, monkeypatch):
    cfg = _config(tmp_path, 100)
    monkeypatch.setattr(Trainer, "step", lambda self: {
        "iteration": self.iteration, "loss": float("nan"), "levels": [], "lr": 1e-3,
        "seconds": 0.0})
    with pytest.raises(AacvpError, match="non-finite"):
        train(cfg, min_scenes=2)
    assert (tmp_path / "run" / "last.pt").exists()


def test_sigterm_saves_the_last_checkpoint(tmp_path):
    # A background run (nohup ... &) ignores SIGINT; `kill` must still save last.pt.
    cfg = _config(tmp_path, 100000)
    train(_config(tmp_path, 1), min_scenes=2)  # the cache, so the child starts training at once
    script = (
        "import signal, sys; from pathlib import Path\n"
        "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        "from aacvp_cli.training.train import TrainConfig, train\n"
        f"cfg = TrainConfig(out_dir=Path({str(cfg.out_dir)!r}), cache_dir=Path("
        f"{str(cfg.cache_dir)!r}), iterations=100000, batch_size=1, size=(32, 24), "
        "scene_views=3, val_every=100000, val_scenes=1, train_scenes=2, "
        "checkpoint_minutes=100, precision='fp32')\n"
        "try:\n    train(cfg, resume=True, min_scenes=2)\nexcept KeyboardInterrupt:\n"
        "    sys.exit(130)\n")
    log = cfg.out_dir / "train_log.csv"
    rows_before = len(log.read_text().splitlines())
    child = subprocess.Popen([sys.executable, "-c", script], env={**os.environ,
                             "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while len(log.read_text().splitlines()) < rows_before + 3 and time.monotonic() < deadline:
        time.sleep(0.2)
    child.send_signal(signal.SIGTERM)
    assert child.wait(timeout=60) == 130
    saved = torch.load(cfg.out_dir / "last.pt", weights_only=False)
    assert saved["iteration"] >= 3  # more than the 1 of the first run: saved on the way out


def test_init_from_a_legacy_checkpoint_copies_the_shared_norms(tmp_path):
    """The paper-layout file (shared BatchNorm, linear planes) starts a level-norm run: every
    tensor carried over, the residual levels' BatchNorm a copy of the shared one."""
    from aacvp_cli.config import LEGACY_NETWORK

    torch.manual_seed(0)
    path = tmp_path / "legacy.pt"
    save_checkpoint(path, AACVPMVSNet(NetworkConfig(**LEGACY_NETWORK)))
    payload = torch.load(path, weights_only=False)
    for key in LEGACY_NETWORK:  # as written before session 6: the fields did not exist
        payload["config"].pop(key)
    torch.save(payload, path)
    legacy = load_model(path)
    assert legacy.config.coarse_spacing == "depth" and not legacy.config.level_norms
    trainer = Trainer(TrainConfig(out_dir=tmp_path, cache_dir=tmp_path, init_weights=path))
    assert trainer.model.config.level_norms and trainer.model.config.coarse_spacing == "inverse"
    state = trainer.model.state_dict()
    for key, value in legacy.state_dict().items():
        assert torch.equal(state[key], value), key
        if key.startswith("regularizer."):
            assert torch.equal(state["residual_" + key], value), key
    # the convolutions stay shared: one update moves both regularisers
    conv = trainer.model.regularizer.conv0[0].weight
    assert conv is trainer.model.residual_regularizer.conv0[0].weight


def test_resume_draws_the_batch_that_was_prefetched_but_not_used(tmp_path):
    """The next batch is drawn in a thread while a step computes; a checkpoint taken then
    stores the rng state before that draw, so a resumed run trains on exactly that batch."""
    from aacvp_cli.data.datasets import cache_scene

    cfg = _config(tmp_path, 5)
    for seed in range(2):
        cache_scene(cfg.cache_dir, seed, 3, (32, 24))
    trainer = Trainer(cfg)
    trainer.refresh_scenes()
    trainer.step()
    trainer.step()  # batch 3 is being drawn now
    trainer.save()
    upcoming, _ = trainer._pending.result()
    resumed = Trainer(cfg, resume=True)
    resumed.refresh_scenes()
    redrawn, _ = resumed.draw_batch()
    for a, b in zip(upcoming, redrawn, strict=True):
        assert torch.equal(a["images"], b["images"]) and torch.equal(a["depth"], b["depth"])


def test_generator_fills_both_families_of_scenes(tmp_path):
    """--object-scenes adds single-object scenes to the same cache as the clutter scenes."""
    import dataclasses

    from aacvp_cli.training.train import start_generator

    cfg = dataclasses.replace(_config(tmp_path, 1), train_scenes=1, object_scenes=2)
    process = start_generator(cfg)
    assert process is not None
    process.join(timeout=120)
    names = sorted(p.name for p in cfg.cache_dir.glob("*.npz"))
    assert names == ["object_000000.npz", "object_000001.npz", "scene_000000.npz"]
    assert start_generator(cfg) is None, "nothing left to generate"


def test_init_without_source_weights_starts_a_source_weight_run_as_the_plain_mean(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "mean.pt"
    plain = AACVPMVSNet(NetworkConfig())
    save_checkpoint(path, plain)
    cfg = TrainConfig(out_dir=tmp_path, cache_dir=tmp_path, init_weights=path,
                      network=NetworkConfig(source_weights=True))
    model = Trainer(cfg).model
    state = model.state_dict()
    for key, value in plain.state_dict().items():
        assert torch.equal(state[key], value), key
    last = model.source_weighting.net[-1]
    assert not last.weight.any() and not last.bias.any()  # exp(0): every source counts once
    # ... but a file with source weights does not start a run without them
    save_checkpoint(tmp_path / "weighted.pt", model)
    cfg = TrainConfig(out_dir=tmp_path, cache_dir=tmp_path, init_weights=tmp_path / "weighted.pt")
    with pytest.raises(InputError, match="cannot start this run"):
        Trainer(cfg)


def test_memory_layouts_train_the_same_step(tmp_path):
    """--layout changes the memory layout only: same loss and same gradients."""
    import dataclasses

    from aacvp_cli.data.datasets import cache_scene

    cfg = dataclasses.replace(_config(tmp_path, 5), size=(64, 48), batch_size=2)
    for seed in range(2):
        cache_scene(cfg.cache_dir, seed, 3, (64, 48))
    results = []
    for layout in ("ncdhw", "volumes", "all"):
        torch.manual_seed(0)
        trainer = Trainer(dataclasses.replace(cfg, layout=layout, precision="fp32"))
        assert trainer.model.channels_last is (layout == "all")
        assert trainer.model.volumes_channels_last is (layout != "ncdhw")
        trainer.refresh_scenes()
        loss = trainer.step()["loss"]
        grads = {k: p.grad.clone() for k, p in trainer.model.named_parameters()
                 if p.grad is not None}
        results.append((loss, grads))
    loss_a, grads_a = results[0]
    scale = max(float(g.norm()) for g in grads_a.values())
    for loss_b, grads_b in results[1:]:
        assert loss_a == pytest.approx(loss_b, rel=1e-4) and grads_a.keys() == grads_b.keys()
        for key, grad in grads_a.items():  # float rounding differs with the layout
            other = grads_b[key]
            if key.endswith("prob.bias"):
                # the logits' bias: the softmax over the planes ignores a constant, so its
                # gradient is zero in exact arithmetic and its sign is rounding noise
                assert max(float(grad.norm()), float(other.norm())) < 1e-5 * scale, key
                continue
            cosine = torch.nn.functional.cosine_similarity(grad.flatten(), other.flatten(), 0)
            assert cosine > 0.999, key


def test_auto_layout_is_channels_last_volumes_for_cpu_float32_only():
    from aacvp_cli.training.config import resolve_layout

    assert resolve_layout("auto", fp32=True, device_type="cpu") == "volumes"
    assert resolve_layout("auto", fp32=False, device_type="cpu") == "ncdhw"
    assert resolve_layout("auto", fp32=True, device_type="cuda") == "ncdhw"
    assert resolve_layout("all", fp32=False, device_type="cpu") == "all"
    with pytest.raises(InputError, match="--layout must be one of"):
        resolve_layout("nhwc", fp32=True, device_type="cpu")


def test_far_planes_move_the_training_sweep_as_inference_does(tmp_path):
    """--far-planes K at training: the coarse sweep ends ``far_end_beyond`` each sample's range
    (the sweep ``aacvp depth --far-planes K`` searches), and 0 keeps it at the range's end."""
    import dataclasses

    from aacvp_cli.data.datasets import cache_scene
    from aacvp_cli.network.hypotheses import far_end_beyond
    from aacvp_cli.training.train import collate, run_batch

    cfg = dataclasses.replace(_config(tmp_path, 1), size=(64, 48), batch_size=2)
    for seed in range(2):
        cache_scene(cfg.cache_dir, seed, 3, (64, 48))
    ends = {}
    for extra in (0.0, 2.0):
        torch.manual_seed(0)
        trainer = Trainer(dataclasses.replace(cfg, far_planes=extra))
        trainer.refresh_scenes()
        batch = collate(trainer.draw_batch()[0], trainer.device)
        out, _, loss, _ = run_batch(trainer.model, batch, trainer.cfg)
        assert torch.isfinite(loss)
        coarse = out["hypotheses"][-1]  # (B, 48, h, w), nearest plane first
        ends[extra] = coarse[:, -1, 0, 0]
        assert torch.allclose(coarse[:, 0, 0, 0], batch["depth_min"].float(), rtol=1e-5)
    lo, hi = batch["depth_min"].tolist(), batch["depth_max"].tolist()
    assert torch.allclose(ends[0.0], torch.tensor(hi), rtol=1e-5)
    beyond = [far_end_beyond(a, b, 48, 2.0, True) for a, b in zip(lo, hi, strict=True)]
    assert torch.allclose(ends[2.0], torch.tensor(beyond), rtol=1e-5)
    assert bool((ends[2.0] > ends[0.0] * 1.01).all())


@pytest.mark.parametrize("clip", [1e-3, 1e6])
def test_the_update_uses_the_configured_gradient_clip(tmp_path, clip):
    """--grad-clip: the gradient the optimizer steps with has at most that norm, and a clip
    above the norm leaves it as it was."""
    import dataclasses

    from aacvp_cli.data.datasets import cache_scene

    cfg = dataclasses.replace(_config(tmp_path, 5), size=(64, 48), grad_clip=clip)
    cache_scene(cfg.cache_dir, 0, 3, (64, 48))
    torch.manual_seed(0)
    trainer = Trainer(cfg)
    trainer.refresh_scenes()
    trainer.step()
    norm = float(torch.linalg.vector_norm(torch.stack(
        [p.grad.norm() for p in trainer.model.parameters() if p.grad is not None])))
    if clip < 1:
        assert norm == pytest.approx(clip, rel=1e-3)
    else:
        assert 1e-3 < norm < clip


def test_coarse_planes_set_the_training_sweep(tmp_path):
    """--coarse-planes: the coarse level sweeps that many planes; the finer ones keep 8."""
    import dataclasses

    from aacvp_cli.data.datasets import cache_scene
    from aacvp_cli.training.train import collate, run_batch

    cfg = dataclasses.replace(_config(tmp_path, 5), size=(64, 48), coarse_planes=16)
    cache_scene(cfg.cache_dir, 0, 3, (64, 48))
    trainer = Trainer(cfg)
    trainer.refresh_scenes()
    samples, _ = trainer.draw_batch()
    out, _, loss, _ = run_batch(trainer.model, collate(samples, trainer.device), cfg)
    assert [h.shape[1] for h in out["hypotheses"]] == [8, 16]
    assert torch.isfinite(loss)
