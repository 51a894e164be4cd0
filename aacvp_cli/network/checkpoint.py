"""Checkpoints: our format (torch zip with state dict, network config, version) and a loader
for state dicts in other layouts (``module.`` prefixes, a ``model`` entry, other layer names).
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch

from aacvp_cli import __version__
from aacvp_cli.config import LEGACY_NETWORK, NetworkConfig
from aacvp_cli.errors import InputError
from aacvp_cli.io.atomic import atomic_write_bytes
from aacvp_cli.network.model import AACVPMVSNet

FORMAT = "aacvp-checkpoint-1"
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "aacvp_synthetic.pt"


def save_checkpoint(path: Path, model: AACVPMVSNet, extra: dict | None = None) -> None:
    """Write ``{format, version, config, state_dict, **extra}`` atomically.

    Refuses a model from ``prepare_for_inference`` (its BatchNorm is folded away).
    """
    if getattr(model, "inference_ready", False):
        raise ValueError("this model was prepared for inference (BatchNorm folded into the "
                         "convolutions); save the original model instead")
    payload = {
        "format": FORMAT,
        "version": __version__,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        **(extra or {}),
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file (recorded in run.json so results name their weights)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_checkpoint(path: Path) -> dict:
    """Load a checkpoint file to a dict on the CPU; InputError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"Weights file {path} does not exist; pass --weights with a checkpoint.")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's to fix
        raise InputError(f"Cannot read the weights file {path} ({type(exc).__name__}).") from exc


def load_model(path: Path | None = None, config: NetworkConfig | None = None) -> AACVPMVSNet:
    """Build the network from a checkpoint (ours or a foreign state dict), strictly.

    ``config`` is only used for foreign state dicts, which carry none.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    return model_from_payload(read_checkpoint(path), path, config)


def model_from_payload(payload, path: Path, config: NetworkConfig | None = None) -> AACVPMVSNet:
    """Build the network from an already-read checkpoint ``payload`` (see ``load_model``).

    ``path`` only names the file in errors; ``config`` is only used for foreign state dicts.
    """
    if isinstance(payload, dict) and payload.get("format") == FORMAT:
        config = NetworkConfig(**{**LEGACY_NETWORK, **payload["config"]})
        state = payload["state_dict"]
    else:  # foreign files have the paper's layout unless told otherwise
        config = config or NetworkConfig(**LEGACY_NETWORK)
        state = map_foreign_state_dict(payload, AACVPMVSNet(config).state_dict(), path)
    model = AACVPMVSNet(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise InputError(
            f"The weights in {path} do not fit the network configuration {config.to_dict()}: "
            f"{first}"
        ) from exc
    return model


def map_foreign_state_dict(payload: dict, reference: dict, path: Path) -> dict:
    """Map a state dict with other key names onto ours by module order and tensor shapes.

    Accepts ``{'model': state}`` / ``{'state_dict': state}`` wrappers and ``module.`` prefixes
    (DataParallel). Tensors are matched in order within the feature extractor and the
    regulariser; the first shape that disagrees is an InputError naming both keys.
    """
    state = payload
    for key in ("model", "state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not state:
        raise InputError(f"{path} holds no state dict.")
    state = {k.removeprefix("module."): v for k, v in state.items() if torch.is_tensor(v)}
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    ours = [k for k in reference if not k.endswith("num_batches_tracked")]
    if len(state) != len(ours):
        raise InputError(
            f"{path} has {len(state)} tensors where the network has {len(ours)}; "
            "it is not an AACVP-MVSNet checkpoint of this configuration."
        )
    mapped = {}
    for (their_key, tensor), our_key in zip(_ordered(state), _ordered_keys(ours), strict=True):
        if tuple(tensor.shape) != tuple(reference[our_key].shape):
            raise InputError(
                f"{path}: tensor {their_key} has shape {tuple(tensor.shape)}, "
                f"but {our_key} needs {tuple(reference[our_key].shape)}."
            )
        mapped[our_key] = tensor
    for key, value in reference.items():
        if key.endswith("num_batches_tracked"):
            mapped[key] = torch.zeros_like(value)
    return mapped


def _is_feature_key(key: str) -> bool:
    return key.startswith("features.") or "feature" in key.lower()


def _ordered(state: dict) -> list[tuple[str, torch.Tensor]]:
    """Feature tensors first, then the rest, each in the file's own order."""
    items = list(state.items())
    return [kv for kv in items if _is_feature_key(kv[0])] + [
        kv for kv in items if not _is_feature_key(kv[0])
    ]


def _ordered_keys(keys: list[str]) -> list[str]:
    return [k for k in keys if _is_feature_key(k)] + [k for k in keys if not _is_feature_key(k)]
