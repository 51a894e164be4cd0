"""Shared pieces of the inference tests: a random-init network and a small synthetic rig."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from aacvp_cli.inference import runner
from aacvp_cli.inference.engine import image_features
from aacvp_cli.inference.predict import ViewInput
from aacvp_cli.network.checkpoint import save_checkpoint
from aacvp_cli.network.fast_inference import prepare_for_inference
from aacvp_cli.network.model import AACVPMVSNet


def random_model(seed: int = 0, gain: float = 1.0) -> AACVPMVSNet:
    """A random-init network in eval mode with non-trivial BatchNorm statistics.

    ``gain`` scales the logits: at 30 the depth varies over most of the range (a random
    network otherwise predicts nearly the middle of the range everywhere).
    """
    torch.manual_seed(seed)
    model = AACVPMVSNet()
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm3d):
            module.running_mean.uniform_(-0.3, 0.3)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
    model.regularizer.prob.weight.data *= gain
    return model.eval()


def random_checkpoint(path: Path, seed: int = 0) -> Path:
    """Save :func:`random_model` as a checkpoint of our format; returns ``path``."""
    save_checkpoint(path, random_model(seed))
    return path


def prepared(precision: str = "fp32", seed: int = 0, gain: float = 30.0) -> AACVPMVSNet:
    """:func:`random_model` prepared for inference on the CPU."""
    return prepare_for_inference(random_model(seed, gain), "cpu", precision)


def rig(height: int, width: int, views: int = 3, seed: int = 1):
    """``(images (V, h, w, 3) float32, K (3, 3), cam_from_world V x (4, 4))``: smooth random
    textures seen by cameras translated sideways (view 0 is the reference)."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((views, height // 8 + 2, width // 8 + 2, 3)).astype(np.float32)
    images = np.stack([
        np.kron(c, np.ones((8, 8, 1), np.float32))[:height, :width] for c in coarse
    ]) * 0.7 + 0.3 * rng.random((views, height, width, 3)).astype(np.float32)
    K = np.array([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1.0]])
    poses = []
    for v in range(views):
        pose = np.eye(4)
        pose[0, 3] = 0.12 * v * (-1) ** v
        pose[1, 3] = 0.03 * v
        poses.append(pose)
    return images, K, poses


def view_inputs(model, images, K, poses, levels: int,
                device: torch.device | None = None) -> list[ViewInput]:
    """ViewInputs of every rig image (features through the real feature path)."""
    out = []
    for image, pose in zip(images, poses, strict=True):
        feats = image_features(model, image, levels, device or torch.device("cpu"))
        out.append(ViewInput(feats, K, pose, image.shape[0], image.shape[1]))
    return out


def interrupt_second_reference(monkeypatch) -> list[str]:
    """Make ``DepthRunner._process`` raise KeyboardInterrupt at the second reference (the first
    one finishes); returns the list the names of the references it was called for go to."""
    real = runner.DepthRunner._process
    calls: list[str] = []

    def interrupted(self, index, entry):
        calls.append(entry.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, index, entry)

    monkeypatch.setattr(runner.DepthRunner, "_process", interrupted)
    return calls
