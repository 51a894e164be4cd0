"""CPU inference kernels (``csrc/cpu_kernels.cpp``), built on first use.

- ``gwc_volume``: projects each reference pixel at each hypothesis into a source, samples the
  source features there and adds the group correlation to the volume in one pass, so the
  (B, C, D, H, W) warped volume of ``warp_features`` is never made;
- ``local_attention``: the attention layer's neighbourhood softmax in one pass per pixel,
  instead of nine shifted copies of the key and value maps;
- ``conv3d_single``: the U-Net's last layer (3x3x3, 16 channels to 1 logit), which oneDNN
  runs at a few GFLOP/s (about 5x faster on the 2-core AMD EPYC, float32).

The extension is compiled with
``torch.utils.cpp_extension`` the first time it is needed (about a minute, then cached per
CPU model under ``~/.cache/torch_extensions``); where that cannot work (no C++ compiler or
ninja) one warning says so and the network runs its tensor code as before.
``AACVP_CPU_KERNELS=0`` turns them off. Same conventions and results as the tensor code up to
float rounding (pixel centres, ``grid_sample(align_corners=False)`` with border padding).
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
from functools import cache
from pathlib import Path

import torch

from aacvp_cli.geometry.warping import relative_projection

log = logging.getLogger(__name__)
SOURCE = Path(__file__).with_name("csrc") / "cpu_kernels.cpp"
ENV_SWITCH = "AACVP_CPU_KERNELS"


def _cpu_tag() -> str:
    """A short tag of this CPU's model and flags: a build made with -march=native for one
    CPU is never loaded on another."""
    text = platform.machine() + platform.processor()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        lines = cpuinfo.read_text(errors="replace").splitlines()
        text += "".join(ln for ln in lines if ln.startswith(("model name", "flags")))[:20000]
    return hashlib.sha256(text.encode()).hexdigest()[:10]


@cache
def load_kernel():
    """The compiled extension module, or None (switched off, or it cannot be built here)."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return None
    try:
        from torch.utils import cpp_extension

        name = f"aacvp_kernels_{_cpu_tag()}_{hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:8]}"
        build = Path(cpp_extension._get_build_directory(name, verbose=False))
        if not (build / f"{name}.so").exists():
            log.warning("compiling the CPU kernels for this machine (once, under a minute)")
        native = ["-march=native"] if platform.machine().lower() in ("x86_64", "amd64") else []
        return cpp_extension.load(name=name, sources=[str(SOURCE)],
                                  extra_cflags=["-O3", "-fopenmp", *native],
                                  extra_ldflags=["-fopenmp"], verbose=False)
    except Exception as error:  # no compiler, no ninja, unsupported platform
        log.warning("CPU kernels unavailable (%s); using the tensor code",
                    str(error).strip().splitlines()[-1] if str(error).strip() else type(error))
        return None


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the kernels can serve these inputs: built, CPU tensors, no autograd."""
    return (
        not torch.is_grad_enabled()
        and all(t.device.type == "cpu" for t in tensors)
        and load_kernel() is not None
    )


def gwc_applicable(ref_features: torch.Tensor, src_features: list[torch.Tensor],
                   groups: int) -> bool:
    """Whether ``gwc_volume`` can serve this call: CPU, no autograd, float32, at most 64
    channels in at most 16 groups (the kernel's limits)."""
    tensors = [ref_features, *src_features]
    channels = ref_features.shape[1]
    return (
        all(t.dtype == torch.float32 for t in tensors)
        and groups <= 16 and channels <= 64 and channels % groups == 0
        and usable(*tensors)
    )


def attention_applicable(x: torch.Tensor, channels: int, kernel_size: int, heads: int) -> bool:
    """Whether ``local_attention`` can serve this layer: CPU, no autograd, at most 64
    channels, a kernel of at most 7 and 256 logits per pixel (the kernel's limits)."""
    return (
        channels <= 64 and kernel_size <= 7 and heads * kernel_size**2 <= 256
        and usable(x)
    )


def gwc_volume(
    ref_features: torch.Tensor,
    src_features: list[torch.Tensor],
    K_ref: torch.Tensor,
    K_src: list[torch.Tensor],
    src_from_ref: list[torch.Tensor],
    depth: torch.Tensor,
    groups: int,
    offset: tuple[int, int] = (0, 0),
    source_weighting=None,
) -> torch.Tensor:
    """Group-wise correlation averaged over the sources that see each sample (0 where none).

    Shapes: ref_features (B, C, H, W) (the tile); src_features S x (B, C, Hs, Ws);
    K_ref (B, 3, 3); K_src S x (B, 3, 3); src_from_ref S x (B, 4, 4); depth (B, D, H, W) ->
    (B, G, D, H, W) float32 in ``channels_last_3d`` memory.
    Convention: pixel-centre; ``offset`` is the tile's top-left pixel.
    ``source_weighting`` (a ``SourceWeighting``): each source's correlation is made on its own
    and weighted per reference pixel, as ``cost_volume.build_cost_volume`` does.
    """
    kernel = load_kernel()
    b, _, h, w = ref_features.shape
    d = depth.shape[1]
    ref = ref_features.permute(0, 2, 3, 1).contiguous()  # NHWC
    depth = depth.float().contiguous()
    total = depth.new_zeros(b, d, h, w, groups)  # NDHWC: the U-Net's channels-last layout
    count = depth.new_zeros(b, d, h, w)
    # with weights: each source alone, into two buffers reused across the sources
    alone = None if source_weighting is None else (torch.empty_like(total),
                                                   torch.empty_like(count))
    for feat, k_src, pose in zip(src_features, K_src, src_from_ref, strict=True):
        rot, trans = relative_projection(K_ref.float(), k_src.float(), pose.float())
        into = (total, count) if alone is None else (alone[0].zero_(), alone[1].zero_())
        kernel.gwc_accumulate(ref, feat.permute(0, 2, 3, 1).contiguous(), rot.contiguous(),
                              trans[..., 0].contiguous(), depth, *into,
                              int(offset[0]), int(offset[1]))
        if alone is not None:
            term, mask = alone
            weight = source_weighting(term.permute(0, 4, 1, 2, 3), mask).exp()[:, 0]  # B,1,H,W
            total.addcmul_(term, weight[..., None])
            count.addcmul_(mask, weight)
    total.div_(torch.where(count > 0, count, torch.ones_like(count))[..., None])
    return total.permute(0, 4, 1, 2, 3)  # (B, G, D, H, W), channels_last_3d strides


def local_attention(qkv: torch.Tensor, rel: torch.Tensor, kernel_size: int,
                    heads: int) -> torch.Tensor:
    """Local self-attention from the concatenated 1x1 projections.

    Shapes: qkv (B, 3C, H, W) (query, key, value channels; float32 or bfloat16, any memory
    format); rel (C, k, k) relative embedding -> (B, C, H, W) in qkv's dtype, NHWC memory.
    Neighbours outside the image are left out of the softmax (``attention.py``'s rule).
    """
    out = load_kernel().local_attention(
        qkv.permute(0, 2, 3, 1).contiguous(), rel.float().flatten(1).t().contiguous(),  # (k*k, C)
        kernel_size, heads,
    )
    return out.permute(0, 3, 1, 2)


def conv3d_single_applicable(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether ``conv3d_single`` can serve this convolution: CPU, no autograd, float32, one
    output channel, a 3x3x3 kernel over at most 64 channels (the kernel's limits)."""
    return (
        x.dtype == torch.float32 and weight.dtype == torch.float32
        and weight.shape[0] == 1 and tuple(weight.shape[2:]) == (3, 3, 3)
        and weight.shape[1] <= 64 and usable(x)
    )


def conv3d_single(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.conv3d(x, weight, bias, padding=1)`` for a single output channel.

    Shapes: x (B, C, D, H, W) float32 (``channels_last_3d`` memory saves a copy); weight
    (1, C, 3, 3, 3); bias (1,) or None -> (B, 1, D, H, W) float32.
    """
    volume = x.permute(0, 2, 3, 4, 1).contiguous()  # NDHWC: a view of channels_last_3d
    taps = weight[0].permute(1, 2, 3, 0).reshape(27, -1).contiguous()  # (27, C)
    out = load_kernel().conv3d_single(volume, taps, 0.0 if bias is None else float(bias[0]))
    return out[:, None]
