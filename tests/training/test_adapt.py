"""``aacvp adapt``: the keep-or-not decision, the record, and its input errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from aacvp_cli.data.synthetic import generate_scene, write_colmap_project
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.network.checkpoint import load_model
from aacvp_cli.training import adapt as adapt_module
from aacvp_cli.training.adapt import AdaptConfig, adapt
from tests.cli.helpers import assert_input_error, run


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    scene = generate_scene(11, 6, (128, 96))
    return write_colmap_project(scene, tmp_path_factory.mktemp("adapt") / "project")


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from tests.inference.helpers import random_checkpoint

    torch.set_num_threads(1)
    return random_checkpoint(tmp_path_factory.mktemp("w") / "random.pt")


def _cfg(**change) -> AdaptConfig:
    base = dict(minutes=0.05, held_out=0.4, size=(64, 48), val_every=2, precision="fp32")
    return AdaptConfig(**{**base, **change})


def test_weights_are_kept_unchanged_when_validation_does_not_improve(project, weights,
                                                                     tmp_path):
    result = adapt(project, tmp_path / "run", _cfg(lr=0.0), weights=weights)
    assert result.iterations > 0 and not result.kept and result.after == result.before
    assert not (tmp_path / "run" / "adapted.pt").exists()
    record = json.loads((tmp_path / "run" / "adapt.json").read_text())
    assert record["kept"] is False and record["held_out_points"] >= 100
    assert len(record["history"]) >= 2


def test_a_better_held_out_score_keeps_the_best_state(project, weights, tmp_path,
                                                      monkeypatch):
    scores = iter([0.1, 0.3, 0.2] + [0.2] * 1000)
    monkeypatch.setattr(adapt_module, "held_out_score", lambda *args, **kw: next(scores))
    result = adapt(project, tmp_path / "run", _cfg(minutes=0.02), weights=weights)
    assert result.kept and result.before == 0.1 and result.after == 0.3
    model = load_model(tmp_path / "run" / "adapted.pt")  # a checkpoint like any other
    assert model.config == load_model(weights).config
    record = torch.load(tmp_path / "run" / "adapted.pt", weights_only=False)["adapt"]
    assert record["before"] == 0.1 and record["weights_sha256"]


def test_a_new_adaptation_sets_an_earlier_ones_weights_aside(project, weights, tmp_path,
                                                            monkeypatch):
    """A second run in the same folder that keeps nothing leaves no adapted.pt behind (the
    folder's adapted.pt is the one adapt.json describes), and the earlier file is kept."""
    scores = iter([0.1, 0.3] + [0.2] * 1000)
    monkeypatch.setattr(adapt_module, "held_out_score", lambda *args, **kw: next(scores))
    run_dir = tmp_path / "run"
    first = adapt(project, run_dir, _cfg(minutes=0.02, depth_check=False), weights=weights)
    assert first.kept
    earlier = (run_dir / "adapted.pt").read_bytes()
    monkeypatch.setattr(adapt_module, "held_out_score", lambda *args, **kw: 0.5)
    second = adapt(project, run_dir, _cfg(minutes=0.02, depth_check=False), weights=weights)
    assert not second.kept and not (run_dir / "adapted.pt").exists()
    assert (run_dir / "adapted_previous.pt").read_bytes() == earlier
    assert json.loads((run_dir / "adapt.json").read_text())["kept"] is False


def test_held_out_score_is_the_same_one_reference_at_a_time_and_batched(project, weights,
                                                                         tmp_path):
    prepared = adapt_module.prepare_project(project, tmp_path / "run", _cfg())
    model = load_model(weights)
    refs = prepared.refs[:3]
    alone = adapt_module.held_out_score(model, prepared.arrays, refs, batch_size=1)
    batched = adapt_module.held_out_score(model, prepared.arrays, refs, batch_size=2)
    assert 0.0 <= alone <= 1.0 and len(refs) == 3
    assert batched == pytest.approx(alone, abs=1e-9)


def test_too_few_points_to_hold_out_is_an_input_error(project, weights, tmp_path):
    result = run("adapt", str(project), "--weights", str(weights), "--minutes", "0.01",
                 "--held-out", "0.05", "--out", str(tmp_path / "run"))
    assert_input_error(result, "too few to hold out", "--held-out 0.05 sets aside",
                       "larger --held-out (about")


def test_adapt_takes_a_photometric_weight_not_the_depth_stage_switch(project, weights,
                                                                      tmp_path):
    """``adapt --photometric W`` is the loss weight; the depth stage's ``--photometric`` is a
    switch of another command and must not replace it (they share cli/options.py)."""
    result = run("adapt", str(project), "--weights", str(weights), "--minutes", "0.01",
                 "--photometric", "0.5", "--held-out", "0.05", "--out", str(tmp_path / "run"))
    assert_input_error(result, "too few to hold out")


def test_an_interrupted_adaptation_resumes_where_it_stopped(project, weights, tmp_path):
    out = tmp_path / "run"

    def stop_at_three(info):
        if info["iteration"] == 3:
            raise KeyboardInterrupt

    first = adapt(project, out, _cfg(minutes=5.0), weights=weights, on_step=stop_at_three)
    assert first.iterations == 3 and OutputLayout(out).adapt_state.is_file()
    seen = []
    resumed = adapt(project, out, _cfg(minutes=5.0), weights=weights, resume=True,
                    on_step=lambda info: seen.append(info["iteration"]) or (
                        info["iteration"] == 6 and stop_at_three({"iteration": 3})))
    assert seen[0] == 4 and resumed.iterations == 6 and resumed.before == first.before
    assert [h["iteration"] for h in resumed.history][:2] == [0, 2]
    with pytest.raises(Exception, match="other settings"):
        adapt(project, out, _cfg(minutes=5.0, seed=3), weights=weights, resume=True)


@pytest.mark.parametrize(("after", "kept"), [(0.4, False), (0.6, True)])
def test_the_depth_stage_check_decides_whether_the_adapted_weights_are_kept(
        project, weights, tmp_path, monkeypatch, after, kept):
    from types import SimpleNamespace

    from aacvp_cli import pipeline
    from aacvp_cli.evaluation import sparse
    from aacvp_cli.evaluation.sparse import observation_rows
    from aacvp_cli.scene.colmap import load_scene

    scores = iter([0.1, 0.3] + [0.2] * 1000)  # better at the training resolution
    monkeypatch.setattr(adapt_module, "held_out_score", lambda *args, **kw: next(scores))
    seen = []
    real_check = sparse.check_scene

    def check_scene(scene, run, **kw):
        report = real_check(scene, run, **kw)  # the real maps of the validation references
        seen.append((run.name, [i.name for i in report.images], report.overall.observations))
        share = {"before": 0.5, "after": after}[run.name]
        return SimpleNamespace(overall=SimpleNamespace(shares=lambda: [share],
                                                       observations=report.overall.observations))

    monkeypatch.setattr(sparse, "check_scene", check_scene)
    out = tmp_path / "run"
    result = pipeline.adapt(project, out, weights=weights, config=_cfg(minutes=0.02),
                            threads=1)
    assert [s[0] for s in seen] == ["before", "after"]
    assert seen[0][1] == seen[1][1] == result.validation_references  # every one has a map
    scene = load_scene(project, out_dir=out, check_images=False)
    points = adapt_module.validation_points(scene, _cfg())
    rows = observation_rows(scene)
    held = sum(int(points[rows[i]].sum()) for i in scene.require_views(seen[0][1]))
    assert 0 < seen[0][2] == held < sum(len(rows[i]) for i in scene.require_views(seen[0][1]))
    assert result.kept is kept and (out / "adapted.pt").is_file() is kept
    assert (out / "adapted_rejected.pt").is_file() is not kept
    record = json.loads((out / "adapt.json").read_text())
    assert record["kept"] is kept and record["depth_check"]["before"] == 0.5
    assert record["depth_check"]["after"] == after and record["after"] == 0.3
    # the depth stage with the chosen weights takes the check's maps over instead of redoing them
    from aacvp_cli.config import InferenceConfig

    chosen = out / "adapted.pt" if kept else weights
    summary = pipeline.depth_maps(scene, out, None, InferenceConfig(
        device="cpu", threads=1, precision="fp32"), chosen)
    assert sorted(summary.skipped) == sorted(result.validation_references)
    assert len(summary.done) + len(summary.skipped) == len(scene.views)


def test_no_depth_check_keeps_what_the_training_resolution_chose(project, weights, tmp_path,
                                                                 monkeypatch):
    from aacvp_cli import pipeline

    scores = iter([0.1, 0.3] + [0.2] * 1000)
    monkeypatch.setattr(adapt_module, "held_out_score", lambda *args, **kw: next(scores))
    result = pipeline.adapt(project, tmp_path / "run", weights=weights,
                            config=_cfg(minutes=0.02, depth_check=False), threads=1)
    assert result.kept and result.depth_check is None
    assert not (tmp_path / "run" / "adapt_check").exists()


def test_a_depth_share_trains_on_crops_at_the_depth_stage_resolution(project, weights,
                                                                     tmp_path, monkeypatch):
    from aacvp_cli.inference.images import auto_levels

    cfg = _cfg(size=(32, 24), depth_share=1.0)  # training arrays: short side 48; images: 96
    prepared = adapt_module.prepare_project(project, tmp_path / "run", cfg)
    assert prepared.arrays["images"].shape[1:3] == (48, 64)
    assert prepared.depth_arrays["images"].shape[1:3] == (96, 128)
    # the same points, at each resolution's pixels (fewer share a pixel at the finer one)
    assert (prepared.depth_arrays["depths"] > 0).sum() >= (prepared.arrays["depths"] > 0).sum()
    np.testing.assert_array_equal(prepared.depth_arrays["K"][:, :2] / 2,
                                  prepared.arrays["K"][:, :2])
    levels = []
    real_run_batch = adapt_module.run_batch

    def run_batch(model, batch, train_cfg):
        levels.append((train_cfg.levels, tuple(batch["images"].shape[-2:])))
        return real_run_batch(model, batch, train_cfg)

    monkeypatch.setattr(adapt_module, "run_batch", run_batch)
    adapt(project, tmp_path / "run", cfg, weights=weights, prepared=prepared)
    expected = min(adapt_module.DEPTH_SCALE_LEVELS, auto_levels(96))
    assert levels and set(levels) == {(expected, (24, 32))}
    assert adapt_module.depth_stage_short_side(load_scene_for(project)) == 96


def load_scene_for(project):
    from aacvp_cli.scene.colmap import load_scene

    return load_scene(project, check_images=False)
