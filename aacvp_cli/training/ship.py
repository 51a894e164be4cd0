"""Turn a training checkpoint into the shipped weights file (model only, a few MB).

Usage: ``python -m aacvp_cli.training.ship runs/synth_v1/best.pt [OUT]``; OUT defaults to the
package's default weights. The optimizer state is dropped; the iteration, the validation
metrics and the training config are kept so the model card can be checked against the file, and
a weight average keeps its record of inputs (``training/average.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from aacvp_cli.network.checkpoint import (
    DEFAULT_WEIGHTS,
    file_sha256,
    model_from_payload,
    read_checkpoint,
    save_checkpoint,
)


def ship(checkpoint: Path, out: Path = DEFAULT_WEIGHTS) -> dict:
    """Write the model-only checkpoint; returns what was recorded (iteration, metrics, sha256).

    The checkpoint is read once (a training checkpoint with its optimizer state can be large).
    """
    payload = read_checkpoint(checkpoint)
    model = model_from_payload(payload, Path(checkpoint))
    keys = ("iteration", "init_iterations", "metrics", "train_config")
    extra = {key: payload.get(key) for key in keys}
    extra.update({key: payload[key] for key in ("averaged", "average_weights", "averaged_sha256")
                  if key in payload})
    save_checkpoint(out, model, extra)
    return {**{k: extra[k] for k in keys[:3]}, "sha256": file_sha256(out), "path": str(out)}


if __name__ == "__main__":
    source = Path(sys.argv[1])
    target = Path(sys.argv[2]) if len(sys.argv) > 2 else DEFAULT_WEIGHTS
    print(ship(source, target))
