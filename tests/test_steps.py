"""The one-step-per-command functions outside ``reconstruct``: what they check before their
progress is entered, what they pass to it, and the typed results they return.

The ``gt`` fixture (6 views with exact depth maps in ``PROJECT/aacvp``) is shared by the
module, so a step that writes into the run folder gets a copy.
"""

from __future__ import annotations

import dataclasses
import shutil
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

from aacvp_cli import pipeline
from aacvp_cli.config import ColmapExportConfig, FusionConfig, MvsnetExportConfig, SynthConfig
from aacvp_cli.errors import InputError


class Bars:
    """A ``progress`` that records what it was entered with and each callback's arguments."""

    def __init__(self):
        self.entered: list = []
        self.calls: list = []

    @contextmanager
    def __call__(self, arg):
        self.entered.append(arg)
        yield lambda *args: self.calls.append(args)


def test_export_steps_count_the_images_they_write(gt, tmp_path):
    bars = Bars()
    result = pipeline.export_mvsnet(gt.project, tmp_path / "mvs",
                                    MvsnetExportConfig(num_src=2), progress=bars)
    assert result == pipeline.ExportResult(tmp_path / "mvs", 6)
    assert bars.entered == [6] and len(bars.calls) == 6
    assert len(list((tmp_path / "mvs" / "cams").glob("*_cam.txt"))) == 6
    bars = Bars()
    result = pipeline.export_colmap(gt.project, tmp_path / "ws", progress=bars)
    assert result == pipeline.ExportResult(tmp_path / "ws", 6)
    assert bars.entered == [None] and len(bars.calls) == 6


def test_export_colmap_checks_the_mask_folder_before_writing(gt, tmp_path):
    with pytest.raises(InputError, match="--mask-dir"):
        pipeline.export_colmap(gt.project, tmp_path / "ws",
                               ColmapExportConfig(mask_dir=str(tmp_path / "none")))
    assert not (tmp_path / "ws").exists()


def test_fuse_checks_the_run_folder_then_fuses_inside_its_progress(gt, tmp_path):
    bars = Bars()
    with pytest.raises(InputError, match="No depth/ folder"):
        pipeline.fuse(gt.project, tmp_path, progress=bars)
    assert bars.entered == []
    project = shutil.copytree(gt.project, tmp_path / "project")
    result = pipeline.fuse(project, config=FusionConfig(preview=False), threads=1,
                           progress=bars)
    assert bars.entered == ["fusion"] and bars.calls[-1][:2] == (6, 6)
    assert result.cloud == project / "aacvp" / "scene.ply" and result.cloud.is_file()


def test_mesh_defaults_beside_the_cloud_and_never_over_it(gt, tmp_path):
    project = shutil.copytree(gt.project, tmp_path / "project")
    cloud = pipeline.fuse(project, config=FusionConfig(preview=False)).cloud
    with pytest.raises(InputError, match="overwrite"):
        pipeline.mesh(cloud, cloud)
    result = pipeline.mesh(cloud, threads=1)
    assert result.path == cloud.with_name("scene_mesh.ply") and result.triangles > 0


def test_synthesize_resumes_and_says_what_it_wrote(tmp_path):
    from aacvp_cli.data.synth_projects import synthesize

    config = SynthConfig(scenes=1, views=3, size=(48, 32), seed=5)
    bars = Bars()
    first = synthesize(tmp_path, config, progress=bars)
    assert first.written == [tmp_path / "scene_0000"] and first.existing == 0
    again = synthesize(tmp_path, SynthConfig(scenes=2, views=3, size=(48, 32), seed=5),
                       progress=bars)
    assert again.written == [tmp_path / "scene_0001"] and again.existing == 1
    assert bars.entered == [1, 1] and bars.calls == [("scene_0000",), ("scene_0001",)]
    with pytest.raises(InputError, match="--family"):
        synthesize(tmp_path / "x", SynthConfig(family="forest"))
    assert not (tmp_path / "x").exists()


def test_run_training_checks_init_then_trains_inside_its_progress(tmp_path, monkeypatch):
    from aacvp_cli.training import train as train_module
    from aacvp_cli.training.config import TrainConfig
    from aacvp_cli.training.run import run_training

    seen = {}

    def fake_train(cfg, resume=False, on_step=None, min_scenes=8):
        seen["device"], seen["resume"] = cfg.device, resume
        on_step({"iteration": 1})
        (Path(cfg.out_dir) / "train_log.csv").write_text(
            "iteration,kind,loss,lr,seconds,abs_rel,within_1pct,scenes\n"
            "1,train,1.0,0.001,0.5,,,1\n1,val,0.5,0.001,,0.1,0.5,1\n")
        return Path(cfg.out_dir) / "best.pt"

    monkeypatch.setattr(train_module, "train", fake_train)
    config = TrainConfig(out_dir=tmp_path / "run", cache_dir=tmp_path / "cache", device="auto",
                         init_weights=tmp_path / "none.pt")
    bars = Bars()
    with pytest.raises(InputError, match="--init"):
        run_training(config, progress=bars)
    assert bars.entered == []
    (tmp_path / "run").mkdir()
    config = TrainConfig(out_dir=tmp_path / "run", cache_dir=tmp_path / "cache", device="auto")
    result = run_training(config, resume=True, progress=bars)
    assert seen["device"] in ("cpu", "cuda", "mps") and seen["resume"] is True
    assert bars.entered == ["training"] and bars.calls == [({"iteration": 1},)]
    assert result.best == tmp_path / "run" / "best.pt" and result.curve.is_file()
    if not torch.cuda.is_available():  # an unavailable device: one clear sentence, no training
        with pytest.raises(InputError, match="no CUDA GPU"):
            run_training(dataclasses.replace(config, device="cuda"), progress=bars)
