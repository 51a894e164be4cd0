"""Average the weights of several checkpoints of one network (a "weight average" or "soup").

Checkpoints along one training run (or fine-tunes from one file) sit in one basin of the loss;
their parameter average is often a flatter, better point than any of them. Every floating
tensor of the state dict is averaged with the given weights (BatchNorm running statistics
included); integer tensors (``num_batches_tracked``) take the largest value. The configs must
agree, except that a file without learned source weights (``source_weights: false``) joins a
run with them as the network those weights start from: its missing weighting layers are the
zero-initialised ones (``network/source_weights.py``: the plain mean). The file records its
inputs (paths, sha256, weights) and, as ``init_iterations``, the longest training history among
them (a checkpoint's ``iteration`` plus its own ``init_iterations``), so a run started from the
average with ``--init`` logs how much training it builds on.

Usage: ``python -m aacvp_cli.training.average OUT IN1 IN2 ... [--weights W1 W2 ...]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

from aacvp_cli.errors import InputError
from aacvp_cli.network.checkpoint import (
    file_sha256,
    model_from_payload,
    read_checkpoint,
    save_checkpoint,
)
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.network.source_weights import initial_weighting_state


def average_states(states: list[dict], weights: list[float]) -> dict:
    """Weighted mean of state dicts with the same keys and shapes (weights summing to 1)."""
    out = {}
    for key in states[0]:
        tensors = [s[key] for s in states]
        if tensors[0].is_floating_point():
            mean = sum(w * t.double() for w, t in zip(weights, tensors, strict=True))
            out[key] = mean.to(tensors[0].dtype)
        else:
            out[key] = torch.stack(tensors).amax(0)
    return out


def average_checkpoints(paths: list[Path], out: Path, weights: list[float] | None = None) -> dict:
    """Write the average of ``paths`` to ``out``; returns what was recorded.

    Raises InputError when the files hold different networks or the weights do not match.
    """
    if len(paths) < 2:
        raise InputError("Give at least two checkpoints to average.")
    weights = weights or [1.0] * len(paths)
    if len(weights) != len(paths) or min(weights) < 0 or sum(weights) <= 0:
        raise InputError("Give one non-negative weight per checkpoint, not all zero.")
    weights = [w / sum(weights) for w in weights]
    payloads = [read_checkpoint(p) for p in paths]
    models = [model_from_payload(payload, p) for payload, p in zip(payloads, paths, strict=True)]
    source_weights = any(m.config.source_weights for m in models)
    target = dataclasses.replace(models[0].config, source_weights=source_weights)
    averaged = AACVPMVSNet(target)
    states = []
    for model, path in zip(models, paths, strict=True):
        if dataclasses.replace(model.config, source_weights=source_weights) != target:
            raise InputError(f"{path} holds another network ({model.config.to_dict()}); "
                             "average one network.")
        state = model.state_dict()
        if source_weights and not model.config.source_weights:
            state.update(initial_weighting_state(averaged))  # the plain mean
        states.append(state)
    averaged.load_state_dict(average_states(states, weights))
    history = max(int(q.get("iteration") or 0) + int(q.get("init_iterations") or 0)
                  for q in payloads)
    record = {"averaged": [str(p) for p in paths], "average_weights": weights,
              "averaged_sha256": [file_sha256(p) for p in paths], "init_iterations": history}
    save_checkpoint(out, averaged, record)
    return {**record, "sha256": file_sha256(out), "path": str(out)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("inputs", nargs="+", type=Path)
    parser.add_argument("--weights", nargs="*", type=float, default=None)
    args = parser.parse_args(argv)
    try:
        print(average_checkpoints(args.inputs, args.out, args.weights))
    except InputError as exc:  # the user's to fix: one sentence, exit 2
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
