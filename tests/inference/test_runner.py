"""The depth stage through ``pipeline.depth_maps``: outputs, resume, failures, OOM retries.

Runs on a copy of ``sample_data/synthetic_room`` with a random-init checkpoint (the ``project``
and ``weights`` fixtures of ``tests/conftest.py``) at a small size
(``--max-size 96``: 96 x 72, one level), so every reference takes well under a second.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from aacvp_cli import pipeline
from aacvp_cli.config import InferenceConfig
from aacvp_cli.inference import runner
from aacvp_cli.inference.plan import plan_depth
from aacvp_cli.inference.predict import RANGE_SLACK
from aacvp_cli.io.layout import OutputLayout
from aacvp_cli.io.pfm import read_pfm
from aacvp_cli.io.views_json import read_views_json
from aacvp_cli.scene.colmap import load_scene
from tests.inference.helpers import interrupt_second_reference, random_checkpoint

SMALL = InferenceConfig(max_size=96, threads=1, device="cpu")


def _run(project: Path, refs, weights, config=SMALL, overwrite=False, out=None):
    scene = load_scene(project, out_dir=out or project / "aacvp", check_images=False)
    return pipeline.depth_maps(scene, out or project / "aacvp", refs, config, weights,
                               overwrite)


def test_outputs_are_finite_positive_inside_the_range_and_described(project, weights):
    summary = _run(project, [0, 5], weights, dataclasses.replace(SMALL, max_size=160))
    assert summary.done == ["0000.jpg", "0005.jpg"] and not summary.failed
    layout = OutputLayout(project / "aacvp")
    views = read_views_json(layout.views_json)
    run = json.loads(layout.run_json.read_text())
    assert run["config_hash"] and len(run["weights_sha256"]) == 64
    assert run["config"]["levels"] == 0 and run["config"]["precision"] in ("bf16", "fp32")
    for name in summary.done:
        entry = views.by_name(name)
        processed = entry.extra["processed"]
        assert (processed["width"], processed["height"]) == (160, 120)
        np.testing.assert_allclose(np.asarray(processed["K"])[:2], entry.K[:2] * 0.25)
        depth, conf = read_pfm(layout.depth(name)), read_pfm(layout.confidence(name))
        assert depth.shape == conf.shape == (120, 160)
        assert np.all(np.isfinite(depth)) and np.all(depth >= 0)
        assert np.all(depth[conf > 0] > 0) and np.all((conf >= 0) & (conf <= 1))
        dmin, dmax = entry.depth_range
        valid = depth[depth > 0]
        assert valid.size > 0.5 * depth.size
        assert valid.min() >= dmin * (1 - RANGE_SLACK) and valid.max() <= dmax * (1 + RANGE_SLACK)
        assert layout.preview(name).is_file()
        assert run["references"][name]["config_hash"] == run["config_hash"]


def test_rerun_skips_finished_references_and_redoes_a_corrupted_one(project, weights):
    first = _run(project, [0, 1], weights)
    assert len(first.done) == 2
    layout = OutputLayout(project / "aacvp")
    again = _run(project, [0, 1, 2], weights)
    assert sorted(again.skipped) == ["0000.jpg", "0001.jpg"] and again.done == ["0002.jpg"]
    data = layout.depth("0001.jpg").read_bytes()
    layout.depth("0001.jpg").write_bytes(data[: len(data) // 2])  # truncated by a crash
    repaired = _run(project, [0, 1, 2], weights)
    assert repaired.done == ["0001.jpg"] and len(repaired.skipped) == 2
    assert read_pfm(layout.depth("0001.jpg")).shape == (72, 96)
    assert len(_run(project, [0, 1], weights, overwrite=True).done) == 2
    changed = _run(project, [0, 1], weights, dataclasses.replace(SMALL, num_src=2))
    assert len(changed.done) == 2, "a different configuration must not reuse old outputs"


def test_corrupt_image_fails_alone_and_is_dropped_as_a_source(project, weights, caplog):
    (project / "images" / "0001.jpg").write_bytes(b"not a jpeg at all")
    summary = _run(project, [0, 1, 2], weights)
    assert list(summary.failed) == ["0001.jpg"] and "0001.jpg" in summary.input_failures
    assert "corrupt" in summary.failed["0001.jpg"]
    assert sorted(summary.done) == ["0000.jpg", "0002.jpg"]
    assert "Skipping source 0001.jpg" in caplog.text
    run = json.loads((project / "aacvp" / "run.json").read_text())
    assert "0001.jpg" in run["failures"] and "0001.jpg" not in run["references"]


def test_out_of_memory_retries_with_a_smaller_budget(project, weights, monkeypatch):
    budgets = []
    real = runner.predict_depth

    def flaky(model, ref, sources, depth_range, levels, cfg, budget, tile, refine):
        budgets.append(budget)
        if len(budgets) == 1:
            raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return real(model, ref, sources, depth_range, levels, cfg, budget, tile, refine)

    monkeypatch.setattr(runner, "predict_depth", flaky)
    summary = _run(project, [3], weights)
    assert summary.done == ["0003.jpg"] and budgets[1] == budgets[0] // 2


def test_out_of_memory_in_feature_extraction_retries_with_a_smaller_cache(project, weights,
                                                                          monkeypatch):
    calls = []
    real = runner.image_features

    def flaky(model, image, levels, device):
        calls.append(getattr(model, "feature_chunk_pixels", None))
        if len(calls) == 1:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory.")
        return real(model, image, levels, device)

    monkeypatch.setattr(runner, "image_features", flaky)
    summary = _run(project, [3], weights)
    assert summary.done == ["0003.jpg"] and calls[1] < calls[0]


def test_other_runtime_errors_fail_only_that_reference(project, weights, monkeypatch):
    real = runner.predict_depth

    def broken(model, ref, sources, depth_range, *args):
        if depth_range == first_range[0]:
            raise ValueError("something broke")
        return real(model, ref, sources, depth_range, *args)

    scene = load_scene(project)
    first_range = [plan_depth(scene, [4], 4, 96).entries[0].depth_range]
    monkeypatch.setattr(runner, "predict_depth", broken)
    summary = _run(project, [4, 6], weights)
    assert summary.failed == {"0004.jpg": "ValueError: something broke"}
    assert summary.done == ["0006.jpg"] and not summary.input_failures


def test_interrupt_keeps_finished_outputs_and_a_rerun_resumes(project, weights, monkeypatch):
    real = runner.DepthRunner._process
    calls = interrupt_second_reference(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        _run(project, [0, 1, 2], weights)
    monkeypatch.setattr(runner.DepthRunner, "_process", real)
    resumed = _run(project, [0, 1, 2], weights)
    assert resumed.skipped == [calls[0]] and len(resumed.done) == 2
    assert not list((project / "aacvp" / "depth").glob(".*.tmp"))


def test_plan_failures_do_not_stop_the_other_references(project, weights, monkeypatch):
    from aacvp_cli.errors import InputError
    from aacvp_cli.inference import plan as plan_module

    real_range, real_sources = plan_module.estimate_depth_range, plan_module.select_sources

    def no_range(scene, ref, *args, **kwargs):
        if ref == 0:
            raise InputError("No sparse point lies in front of image 0000.jpg.")
        return real_range(scene, ref, *args, **kwargs)

    def no_sources(scene, num_src, refs, **kwargs):
        out = real_sources(scene, num_src=num_src, refs=refs, **kwargs)
        out[1].sources = []
        return out

    monkeypatch.setattr(plan_module, "estimate_depth_range", no_range)
    monkeypatch.setattr(plan_module, "select_sources", no_sources)
    summary = _run(project, [0, 1, 2], weights)
    assert set(summary.failed) == {"0000.jpg", "0001.jpg"} == summary.input_failures
    assert "no source view" in summary.failed["0001.jpg"]
    assert summary.done == ["0002.jpg"]


def test_maps_of_adapts_check_are_taken_over_only_with_the_same_weights_and_settings(
        project, weights, tmp_path):
    root = project / "aacvp"
    check = OutputLayout(root).adapt_check("after")
    assert _run(project, [0, 1], weights, out=check).done == ["0000.jpg", "0001.jpg"]
    taken = _run(project, [0, 1, 2], weights, out=root)
    assert sorted(taken.skipped) == ["0000.jpg", "0001.jpg"] and taken.done == ["0002.jpg"]
    layout, source = OutputLayout(root), OutputLayout(check)
    for name in ("0000.jpg", "0001.jpg"):
        assert layout.depth(name).read_bytes() == source.depth(name).read_bytes()
        assert layout.confidence(name).is_file() and layout.preview(name).is_file()
    record = json.loads(layout.run_json.read_text())
    assert record["references"]["0000.jpg"]["adopted_from"] == str(check)
    assert "adopted_from" not in record["references"]["0002.jpg"]
    # other settings (a different hash) or other weights: computed, not taken over
    other = project / "other_run"
    _run(project, [0], weights, out=OutputLayout(other).adapt_check("before"))
    changed = _run(project, [0], weights, dataclasses.replace(SMALL, num_src=2), out=other)
    assert changed.done == ["0000.jpg"]
    other_weights = random_checkpoint(tmp_path / "other.pt", seed=1)
    assert _run(project, [1], other_weights, out=root).done == ["0001.jpg"]
