"""How much a synthetic batch and a real-project batch each push the weights (no update).

Builds the trainer of a run's ``train_config.json`` (its ``--init`` weights, its cache and
real projects), draws BATCHES synthetic and BATCHES real batches alternately, and prints per
kind the mean loss, the supervised part (sparse points on real batches), the photometric part
and the gradient norm before clipping (training clips at the run's ``--grad-clip``). Prints a
Markdown table.

    python benchmarks/batch_gradients.py runs/s30p/train_config.json [--batches 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from aacvp_cli.config import NetworkConfig  # noqa: E402
from aacvp_cli.training.config import TrainConfig  # noqa: E402
from aacvp_cli.training.train import Trainer, batch_loss, collate  # noqa: E402


def load_config(path: Path, out_dir: Path) -> TrainConfig:
    data = json.loads(path.read_text())
    data.update(out_dir=out_dir, cache_dir=Path(data["cache_dir"]),
                init_weights=Path(data["init_weights"]) if data["init_weights"] else None,
                size=tuple(data["size"]), lr_milestones=tuple(data["lr_milestones"]),
                network=NetworkConfig(**data["network"]))
    return TrainConfig(**data)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path, help="a run's train_config.json")
    parser.add_argument("--batches", type=int, default=10, help="batches of each kind")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config(args.config, Path(tmp))
        trainer = Trainer(cfg, False)
        trainer.refresh_scenes()
        if not trainer.real_paths:
            raise SystemExit(f"{args.config}: the run has no real projects in its cache")
        trainer.model.train()
        rows: dict[str, list[tuple[float, float, float]]] = {"synthetic": [], "real": []}
        for real in [False, True] * args.batches:
            trainer.cfg = dataclasses.replace(cfg, real_share=1.0 if real else 0.0)
            samples, photometric = trainer.draw_batch()
            batch = collate(samples, trainer.device)
            supervised, loss, _ = batch_loss(trainer.model, batch, trainer.cfg, photometric)
            trainer.model.zero_grad(set_to_none=True)
            loss.backward()
            norm = torch.nn.utils.clip_grad_norm_(trainer.model.parameters(), float("inf"))
            rows["real" if real else "synthetic"].append(
                (float(loss.detach()), float(supervised.detach()), float(norm)))
    print(f"{args.config} (init {cfg.init_weights}, photometric weight {cfg.photometric}), "
          f"{args.batches} batches of {cfg.batch_size} each\n")
    print("| batches | loss | supervised | photometric + smoothness | gradient norm: median "
          f"| mean | share clipped at {cfg.grad_clip:g} |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for kind, values in rows.items():
        a = np.array(values)
        print(f"| {kind} | {a[:, 0].mean():.3f} | {a[:, 1].mean():.3f} | "
              f"{(a[:, 0] - a[:, 1]).mean():.3f} | {np.median(a[:, 2]):.2f} | "
              f"{a[:, 2].mean():.2f} | {(a[:, 2] > cfg.grad_clip).mean():.2f} |")


if __name__ == "__main__":
    main()
