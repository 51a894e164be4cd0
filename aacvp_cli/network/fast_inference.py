"""Preparing the network for fast inference: eval, folded BatchNorm, memory formats, precision.

Measured on the 2-core AMD EPYC (AVX-512 BF16) development machine with torch 2.13, see
``benchmarks/results_network.md``: bfloat16 autocast is the largest win on a CPU that runs it
natively; channels-last helps the 2D convolutions in float32; in float32 the 3D U-Net is 3-4x
faster through fused oneDNN kernels (``fast_layers``) than through PyTorch's default choice.

Run the prepared model under ``torch.inference_mode()``; the fast layers fall back to the
reference code whenever autograd is on.
"""

from __future__ import annotations

import copy
import platform

import torch

from aacvp_cli.errors import InputError
from aacvp_cli.network import cpu_kernels
from aacvp_cli.network.fast_layers import swap_fast_layers
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.network.regularization import fold_batchnorm, untie

PRECISIONS = ("auto", "bf16", "fp32")


def bf16_native(device: torch.device | str) -> bool:
    """Whether ``device`` runs bfloat16 matrix products natively (AVX-512 BF16 / AMX, or CUDA)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    x86 = [getattr(torch.cpu, name, None) for name in
           ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if platform.machine().lower() in ("x86_64", "amd64") and all(x86):
        # oneDNN also "supports" bf16 on plain AVX-512 by emulation, slower than float32.
        return any(check() for check in x86)
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(check is not None and check())


def bf16_supported(device: torch.device | str) -> bool:
    """Whether ``device`` runs bfloat16 convolutions at all, natively or (oneDNN on plain
    AVX-512) emulated; a CPU with AVX2 only does not (oneDNN refuses them)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bf16_native(device)
    if device.type != "cpu":
        return True
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return torch.backends.mkldnn.is_available() and bool(check is None or check())


def resolve_precision(precision: str, device: torch.device | str) -> torch.dtype | None:
    """``amp_dtype`` for a precision name: ``bf16`` -> bfloat16, ``fp32`` -> None, ``auto`` ->
    bfloat16 where ``bf16_native(device)``, else None. ``InputError`` for ``bf16`` on a device
    that cannot run it (``bf16_supported``).
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, not {precision!r}")
    if precision == "auto":
        precision = "bf16" if bf16_native(device) else "fp32"
    if precision == "bf16" and not bf16_supported(device):
        raise InputError(f"--precision bf16 needs a device that runs bfloat16 (on the CPU: "
                         f"AVX-512 or AVX-NE-CONVERT); this {torch.device(device).type} does "
                         "not: use --precision auto or fp32.")
    return torch.bfloat16 if precision == "bf16" else None


def prepare_for_inference(
    model: AACVPMVSNet,
    device: torch.device | str = "cpu",
    precision: str = "auto",
    channels_last: bool | None = None,
    inplace: bool = False,
) -> AACVPMVSNet:
    """A copy of ``model`` (or ``model`` itself with ``inplace``) ready for inference on ``device``.

    - eval mode, parameters frozen, BatchNorm folded into the 3D convolutions;
    - ``precision``: ``bf16`` (autocast of the convolutions and the attention; warping, cost
      volume, softmax and depth regression stay float32), ``fp32`` (everything float32), or
      ``auto`` (bf16 where the device runs it natively, see ``bf16_native``);
    - ``channels_last`` (default: on the CPU): NHWC 2D convolutions (the attention stays
      NCHW, where it is faster), NDHWC 3D U-Net weights and cost volumes;
    - fast inference layers (``fast_layers.swap_fast_layers``): attention and U-Net always,
      fused oneDNN convolutions with their activation on the CPU (float32 and bfloat16), and
      on the CPU the kernels of ``cpu_kernels`` (fused plane sweep + correlation, one-pass
      attention), compiled here the first time on a machine.

    The result computes the same function as ``model.eval()`` up to rounding: fp32 depths
    agree to ~1e-6 relative; bf16 logits differ by up to ~10 % of their spread (random
    weights; tests/network/test_fast_inference.py). Its state dict lacks the BatchNorm
    entries: keep saving checkpoints from the training model (``save_checkpoint`` refuses).
    """
    device = torch.device(device)
    model = model if inplace else copy.deepcopy(model)
    model.eval()
    regularizers = [model.regularizer]
    if getattr(model, "residual_regularizer", None) is not None:
        regularizers.append(untie(model.residual_regularizer))  # folding rewrites weights
    for regularizer in regularizers:
        fold_batchnorm(regularizer)
    model.requires_grad_(False)  # after the fold, which makes new parameters
    model.to(device)
    model.amp_dtype = resolve_precision(precision, device)
    model.channels_last = device.type == "cpu" if channels_last is None else channels_last
    model.volumes_channels_last = model.channels_last
    if model.channels_last:
        model.features.convs.to(memory_format=torch.channels_last)  # not the attention
        for regularizer in regularizers:
            regularizer.to(memory_format=torch.channels_last_3d)
    swap_fast_layers(model, onednn_3d=device.type == "cpu")
    if device.type == "cpu":
        cpu_kernels.load_kernel()  # built here, once, rather than inside the first view
    model.inference_ready = True
    return model
