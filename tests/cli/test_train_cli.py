"""``aacvp train`` through the CLI: options reach the run's config; input errors are one line."""

from pathlib import Path

import pytest
import torch

from tests.cli.helpers import assert_input_error, run


def test_recipe_options_reach_the_training_config(tmp_path, monkeypatch):
    from aacvp_cli.training import train as train_module

    seen = {}

    def fake_train(cfg, resume=False, on_step=None, min_scenes=8):
        seen["cfg"] = cfg
        (Path(cfg.out_dir)).mkdir(parents=True, exist_ok=True)
        (Path(cfg.out_dir) / "train_log.csv").write_text(
            "iteration,kind,loss,lr,seconds,abs_rel,within_1pct,scenes\n1,train,1.0,0.001,0.5,,,1\n")
        return Path(cfg.out_dir) / "best.pt"

    monkeypatch.setattr(train_module, "train", fake_train)
    result = run("train", "--out", tmp_path / "run", "--cache", tmp_path / "cache",
                 "--coarse-ce", "0.5", "--min-visible", "2", "--far-planes", "2",
                 "--min-visible-from", "0.9", "--device", "cpu", "--source-weights",
                 "--pose-noise", "1.5", "--grad-clip", "40",
                 "--coarse-planes", "96", "--relight", "0.3", "--facade-scenes", "40",
                 "--features", "light")
    assert result.exit_code == 0, result.output
    cfg = seen["cfg"]
    assert cfg.coarse_ce == 0.5 and cfg.min_visible == 2 and cfg.far_planes == 2.0
    assert cfg.min_visible_from == 0.9 and cfg.device == "cpu" and cfg.pose_noise == 1.5
    assert cfg.network.source_weights and cfg.grad_clip == 40.0
    assert cfg.coarse_planes == 96
    assert cfg.relight == 0.3 and cfg.facade_scenes == 40
    assert cfg.network.feature_layout == "light"


@pytest.mark.parametrize("validated", [True, False])
def test_the_summary_names_best_pt_only_when_a_validation_wrote_it(tmp_path, monkeypatch,
                                                                    validated):
    from aacvp_cli.training import train as train_module

    def fake_train(cfg, resume=False, on_step=None, min_scenes=8):
        out = Path(cfg.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_log.csv").write_text(
            "iteration,kind,loss,lr,seconds,abs_rel,within_1pct,scenes\n1,train,1.0,0.001,0.5,,,1\n")
        (out / "last.pt").write_bytes(b"")
        if validated:
            (out / "best.pt").write_bytes(b"")
        return out / "best.pt"

    monkeypatch.setattr(train_module, "train", fake_train)
    result = run("train", "--out", tmp_path / "run", "--cache", tmp_path / "cache",
                 "--device", "cpu", "--max-minutes", "0.1")
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    if validated:
        assert f"best checkpoint: {tmp_path / 'run' / 'best.pt'}" in text
    else:
        assert "best checkpoint" not in text
        assert "no validation ran yet" in text and "last.pt" in text


def test_negative_weights_are_refused(tmp_path):
    result = run("train", "--out", tmp_path / "run", "--coarse-ce", "-1")
    assert result.exit_code == 2


def test_a_negative_pose_noise_is_one_sentence(tmp_path):
    assert_input_error(run("train", "--out", tmp_path / "run", "--pose-noise", "-1"),
                       "--pose-noise")


def test_a_relight_out_of_range_is_one_sentence(tmp_path):
    assert_input_error(run("train", "--out", tmp_path / "run", "--relight", "1.5"), "--relight")


@pytest.mark.parametrize("size", ["320", "8x8", "320x256x3", "axb"])
def test_a_bad_size_is_one_sentence_and_starts_nothing(tmp_path, size):
    assert_input_error(run("train", "--out", tmp_path / "run", "--size", size),
                       "--size", "WIDTHxHEIGHT")
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_an_unavailable_device_is_one_sentence(tmp_path):
    result = run("train", "--out", tmp_path / "run", "--cache", tmp_path / "cache",
                 "--device", "cuda")
    assert_input_error(result, "no CUDA GPU")
    assert not (tmp_path / "run" / "train_config.json").exists()


def test_pseudo_labels_without_their_projects_are_one_sentence(tmp_path):
    result = run("train", "--out", tmp_path / "run", "--cache", tmp_path / "cache",
                 "--device", "cpu", "--project", tmp_path / "a", "--pseudo-labels",
                 tmp_path / "r1", "--pseudo-labels", tmp_path / "r2")
    assert_input_error(result, "pairs with --project")


@pytest.mark.parametrize("args", [["--far-planes", "49"], ["--far-planes", "-1"],
                                  ["--min-visible-from", "1"], ["--min-visible-from", "-0.5"],
                                  ["--grad-clip", "0"], ["--coarse-planes", "1"],
                                  ["--plane-motion", "-1"], ["--features", "tiny"],
                                  ["--coarse-spacing", "log"]])
def test_recipe_values_out_of_range_are_one_sentence(tmp_path, args):
    result = run("train", "--out", tmp_path / "run", "--cache", tmp_path / "cache",
                 "--device", "cpu", *args)
    assert_input_error(result, args[0])
    assert not (tmp_path / "run" / "train_config.json").exists()
