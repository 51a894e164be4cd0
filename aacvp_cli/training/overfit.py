"""The one-sample overfit check: can the training recipe fit a single sample?

A recipe (network, hypotheses, ground-truth masks, loss) that cannot drive the loss of one
sample close to zero will not fit ten thousand. ``overfit_one_sample`` trains fresh weights on
one fixed synthetic sample (no jitter, same reference and sources every step) and reports the
loss curve and the depth metrics on that very sample. Run it after any change to the losses,
masks, hypotheses or the network (``tests/training/test_overfit.py``,
``benchmarks/bench_overfit.py``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from aacvp_cli.config import NetworkConfig
from aacvp_cli.data.datasets import SampleConfig, cache_scene, load_scene_arrays, make_sample
from aacvp_cli.network.fast_inference import resolve_precision
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.training.config import resolve_layout
from aacvp_cli.training.losses import depth_metrics
from aacvp_cli.training.train import VALIDATION_SEED, TrainConfig, collate, run_batch


@dataclass
class OverfitResult:
    """losses: one per iteration; abs_rel / within_1pct: the finest level on the sample after
    training, in train mode (batch statistics, what was fitted) and eval mode (running
    statistics, what inference uses)."""

    losses: list[float]
    abs_rel: float
    within_1pct: float
    eval_abs_rel: float
    eval_within_1pct: float
    seconds: float

    def summary(self) -> str:
        return (f"loss {self.losses[0]:.3f} -> {min(self.losses):.3f} (last {self.losses[-1]:.3f})"
                f", AbsRel {self.abs_rel:.4f}, within 1 % {self.within_1pct:.3f}; eval mode "
                f"AbsRel {self.eval_abs_rel:.4f}, within 1 % {self.eval_within_1pct:.3f}; "
                f"{len(self.losses)} iterations in {self.seconds:.1f} s")


def overfit_one_sample(
    cache: Path,
    iterations: int = 120,
    size: tuple[int, int] = (48, 32),
    levels: int = 1,
    views: int = 3,
    lr: float = 1e-3,
    network: NetworkConfig | None = None,
    loss_units: str = "planes",
    gt_tolerance: float | None = None,
    seed: int = VALIDATION_SEED,
    torch_seed: int = 0,
    precision: str = "auto",
    coarse_ce: float = 0.0,
    min_visible: int = 0,
) -> OverfitResult:
    """Train fresh weights (Adam) on one sample of scene ``seed`` at ``size``, fed twice per
    batch (the same loss and gradients as alone; see the comment at the batch).

    ``precision``: ``fp32``, ``bf16``, or ``auto`` (bf16 where the CPU runs it natively: the
    3D convolutions' float32 training kernels are 5-10x slower there).

    ``size`` is (W, H), multiples of ``2**levels``; the scene is rendered at that size (8
    views) into ``cache``. The defaults are the test's check (``tests/training/
    test_overfit.py``). The reference is view 0 with its best ``views - 1`` sources.
    """
    torch.manual_seed(torch_seed)
    arrays = load_scene_arrays(cache_scene(Path(cache), seed, 8, size))
    sample_cfg = SampleConfig(views, size, scale_jitter=1.0, colour_jitter=False,
                              source_pool=views - 1, min_visible=min_visible)
    # The sample twice: the same loss, gradients and batch statistics as the sample alone,
    # and PyTorch's CPU heuristic sends float32 3D convolutions of a batch of one this small
    # (N * C * D * H under 20,480) to its native path instead of oneDNN's: 2.2x slower per
    # iteration for half the work (2-core AMD EPYC, session 16).
    sample = make_sample(arrays, sample_cfg, np.random.default_rng(0), ref=0)
    batch = collate([sample, sample], "cpu")
    cfg = TrainConfig(out_dir=Path(cache), cache_dir=Path(cache), levels=levels,
                      num_views=views, size=size, precision="fp32",
                      network=network or NetworkConfig(), loss_units=loss_units,
                      coarse_ce=coarse_ce)
    if gt_tolerance is not None:
        cfg = replace(cfg, gt_tolerance=gt_tolerance)
    model = AACVPMVSNet(cfg.network).train()
    model.amp_dtype = resolve_precision(precision, "cpu")
    model.set_layout(resolve_layout("auto", model.amp_dtype is None, "cpu"))
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    losses, start = [], time.perf_counter()
    for _ in range(iterations):
        _, _, loss, _ = run_batch(model, batch, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optimizer.step()
        losses.append(float(loss.detach()))
    scores = []
    with torch.no_grad():
        for train_mode in (True, False):
            model.train(train_mode)
            out, gt, _, _ = run_batch(model, batch, cfg)
            scores.append(depth_metrics(out["depths"][0], gt[0], batch["depth_min"],
                                        batch["depth_max"]))
    return OverfitResult(losses, scores[0]["abs_rel"], scores[0]["within_1pct"],
                         scores[1]["abs_rel"], scores[1]["within_1pct"],
                         time.perf_counter() - start)
