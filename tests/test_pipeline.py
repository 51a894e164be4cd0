"""``pipeline.reconstruct``: its stages in order (the poses chosen first), each inside
``progress(stage)`` and reported to ``on_stage``, and ``adapt_config``'s weights used when kept.

A copy of ``sample_data/synthetic_room`` (the ``project`` fixture) at 96 pixels, with the
shipped weights (random ones fuse no pixel).
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

from aacvp_cli import pipeline
from aacvp_cli.config import InferenceConfig
from aacvp_cli.inference.runner import ProgressEvent

CONFIG = InferenceConfig(max_size=96, threads=1, device="cpu")


class Recorder:
    """``progress`` and ``on_stage`` that write down what happens, in order."""

    def __init__(self):
        self.log: list[tuple] = []
        self.calls: dict[str, list] = {}

    @contextmanager
    def progress(self, stage: str):
        self.log.append(("enter", stage))
        self.calls[stage] = []
        yield lambda *args: self.calls[stage].append(args)
        self.log.append(("exit", stage))

    def on_stage(self, stage: str, result) -> None:
        self.log.append(("done", stage, result))


def test_depth_then_fusion_each_inside_its_progress(project, tmp_path):
    seen = Recorder()
    result = pipeline.reconstruct(project, tmp_path / "run", refs=["1", "2", "3"],
                                  config=CONFIG, progress=seen.progress,
                                  on_stage=seen.on_stage)
    assert [entry[:2] for entry in seen.log] == [
        ("done", "poses"), ("enter", "depth"), ("exit", "depth"), ("done", "depth"),
        ("enter", "fusion"), ("exit", "fusion"), ("done", "fusion")]
    assert seen.log[0][2] is result.poses and not result.poses.refined  # 0.57 px: kept
    assert seen.log[3][2] is result.depth and seen.log[6][2] is result.fusion
    events = [args[0] for args in seen.calls["depth"]]
    assert all(isinstance(event, ProgressEvent) for event in events)
    assert [event.kind for event in events] == ["start", "done", "done", "done"]
    assert seen.calls["fusion"] and seen.calls["fusion"][-1][:2] == (3, 3)
    assert result.cloud == tmp_path / "run" / "scene.ply" and result.cloud.is_file()
    assert result.adapted is None


def test_adapt_runs_first_and_its_kept_weights_are_used(project, tmp_path, monkeypatch):
    seen = Recorder()
    used = {}
    kept = SimpleNamespace(kept=True, path=str(pipeline.default_weights()))

    def fake_adapt(project, out, images, weights, config, threads, resume=False,
                   progress=None):
        used["adapt"] = (weights, config, threads)
        return kept

    real_depth = pipeline.depth

    def depth(*args, **kwargs):
        used["depth"] = args[5]
        return real_depth(*args, **kwargs)

    monkeypatch.setattr(pipeline, "adapt", fake_adapt)
    monkeypatch.setattr(pipeline, "depth", depth)
    result = pipeline.reconstruct(project, tmp_path / "run", refs=["1"], config=CONFIG,
                                  weights=Path("given.pt"), fuse_cloud=False,
                                  adapt_config="ADAPT", progress=seen.progress,
                                  on_stage=seen.on_stage)
    assert [entry[:2] for entry in seen.log] == [
        ("done", "poses"), ("done", "adapt"), ("enter", "depth"), ("exit", "depth"),
        ("done", "depth")]
    assert used["adapt"] == (Path("given.pt"), "ADAPT", 1)
    assert used["depth"] == Path(kept.path) and result.adapted is kept
    assert result.fusion is None and result.depth.done == ["0000.jpg"]
