"""The CPU kernels compute what the tensor code computes; without them the tensor code runs."""

import pytest
import torch

from aacvp_cli.network import cpu_kernels
from aacvp_cli.network.attention import LocalSelfAttention
from aacvp_cli.network.cost_volume import build_cost_volume
from aacvp_cli.network.fast_layers import FastLocalSelfAttention

needs_kernels = pytest.mark.skipif(cpu_kernels.load_kernel() is None,
                                   reason="the CPU kernels cannot be built here (no compiler?)")


def _sweep_inputs(b=2, c=16, h=23, w=31, d=5, sources=3):
    """Features, cameras sideways and tilted, smooth per-pixel depths (B, D, H, W) 1.5-3."""
    gen = torch.Generator().manual_seed(3)
    ref = torch.randn(b, c, h, w, generator=gen)
    srcs = [torch.randn(b, c, h + 3, w - 2, generator=gen) for _ in range(sources)]
    K = torch.tensor([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]]).expand(b, 3, 3).clone()
    poses = []
    for s in range(sources):
        pose = torch.eye(4).expand(b, 4, 4).clone()
        angle = torch.tensor(0.05 * (s + 1))
        pose[:, 0, 0], pose[:, 0, 2] = torch.cos(angle), torch.sin(angle)
        pose[:, 2, 0], pose[:, 2, 2] = -torch.sin(angle), torch.cos(angle)
        pose[:, 0, 3] = 0.2 * (-1) ** s
        poses.append(pose)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    depth = (1.5 + xx + 0.5 * yy)[None, None] + 0.05 * torch.arange(d).view(1, d, 1, 1)
    depth = depth.expand(b, d, h, w) * torch.tensor([1.0, 0.7])[:b].view(b, 1, 1, 1)
    return ref, srcs, K, [K] * sources, poses, depth.contiguous()


@needs_kernels
@pytest.mark.parametrize("offset", [(0, 0), (4, 7)])
def test_fused_sweep_equals_warping_then_correlation(offset, monkeypatch):
    inputs = _sweep_inputs()
    with torch.inference_mode():
        fused = build_cost_volume(*inputs, groups=4, offset=offset)
        monkeypatch.setattr(cpu_kernels, "usable", lambda *tensors: False)
        reference = build_cost_volume(*inputs, groups=4, offset=offset)
    assert fused.shape == reference.shape == (2, 4, 5, 23, 31)
    assert fused.is_contiguous(memory_format=torch.channels_last_3d)
    # Parts of the tile project outside some sources (count < sources): those samples too.
    assert (reference == 0).float().mean() < 0.5
    close = torch.isclose(fused, reference, rtol=1e-4, atol=1e-4)
    # A sample that lands exactly on a source's border may round to the other side of the
    # inside test in one of the two; there are at most a handful.
    assert close.float().mean() > 0.999, (fused - reference).abs().max()


@needs_kernels
def test_fused_sweep_serves_other_group_counts_and_not_autograd(monkeypatch):
    inputs = _sweep_inputs(b=1, c=8, d=3, sources=2)
    with torch.inference_mode():
        fused = build_cost_volume(*inputs, groups=2)
        monkeypatch.setattr(cpu_kernels, "usable", lambda *tensors: False)
        reference = build_cost_volume(*inputs, groups=2)
    assert torch.isclose(fused, reference, rtol=1e-4, atol=1e-4).float().mean() > 0.999
    monkeypatch.undo()
    ref = inputs[0].clone().requires_grad_(True)
    volume = build_cost_volume(ref, *inputs[1:], groups=2)  # autograd: the tensor code
    volume.sum().backward()
    assert ref.grad is not None


@needs_kernels
@pytest.mark.parametrize("heads", [1, 2])
def test_attention_kernel_equals_the_reference_layer(heads):
    torch.manual_seed(heads)
    reference = LocalSelfAttention(16, 16, 3, heads).eval()
    fast = LocalSelfAttention(16, 16, 3, heads).eval()
    fast.load_state_dict(reference.state_dict())
    fast.__class__ = FastLocalSelfAttention
    x = 3 * torch.randn(2, 16, 13, 21)  # large logits: the softmax must not underflow
    with torch.inference_mode():
        expected = reference(x)
        torch.testing.assert_close(fast(x), expected, rtol=1e-5, atol=1e-5)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = fast(x.contiguous(memory_format=torch.channels_last))
    assert low.dtype == torch.bfloat16
    assert (low.float() - expected).abs().max() < 0.05 * expected.abs().max()


def test_switched_off_kernels_leave_the_tensor_code(monkeypatch):
    monkeypatch.setenv(cpu_kernels.ENV_SWITCH, "0")
    cpu_kernels.load_kernel.cache_clear()
    try:
        assert cpu_kernels.load_kernel() is None
        inputs = _sweep_inputs(b=1, d=2, sources=1)
        with torch.inference_mode():
            volume = build_cost_volume(*inputs, groups=4)
        assert volume.shape == (1, 4, 2, 23, 31)
    finally:
        cpu_kernels.load_kernel.cache_clear()


def test_layers_beyond_the_kernels_limits_run_the_tensor_code():
    reference = LocalSelfAttention(16, 16, 9, 1).eval()  # the kernel takes k <= 7
    fast = LocalSelfAttention(16, 16, 9, 1).eval()
    fast.load_state_dict(reference.state_dict())
    fast.__class__ = FastLocalSelfAttention
    x = torch.randn(1, 16, 11, 12)
    with torch.inference_mode():
        assert torch.equal(fast(x), reference(x))
        inputs = _sweep_inputs(b=1, c=80, d=2, sources=1)  # the kernel takes C <= 64
        assert not cpu_kernels.gwc_applicable(inputs[0], inputs[1], 4)
        assert build_cost_volume(*inputs, groups=4).shape == (1, 4, 2, 23, 31)


@needs_kernels
@pytest.mark.parametrize("shape", [(1, 16, 1, 1, 1), (1, 16, 2, 3, 2), (2, 16, 3, 4, 5),
                                   (1, 16, 3, 5, 14), (3, 16, 1, 2, 6), (1, 8, 2, 3, 7)])
@pytest.mark.parametrize("channels_last", [True, False])
def test_one_channel_convolution_equals_conv3d(shape, channels_last):
    """Rows shorter than, equal to and longer than the four-voxel blocks, every border case;
    16 channels (the blocked path) and 8 (the generic one), either memory layout."""
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(shape, generator=gen)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    conv = torch.nn.Conv3d(shape[1], 1, 3, padding=1)
    with torch.inference_mode():
        expected = torch.nn.functional.conv3d(x, conv.weight, conv.bias, padding=1)
        assert cpu_kernels.conv3d_single_applicable(x, conv.weight)
        out = cpu_kernels.conv3d_single(x, conv.weight, conv.bias)
    assert out.shape == expected.shape
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_one_channel_convolution_is_not_taken_beyond_its_case():
    x = torch.randn(1, 16, 2, 3, 4)
    assert not cpu_kernels.conv3d_single_applicable(x, torch.randn(2, 16, 3, 3, 3))
    assert not cpu_kernels.conv3d_single_applicable(x, torch.randn(1, 16, 1, 3, 3))
    assert not cpu_kernels.conv3d_single_applicable(x.double(), torch.randn(1, 16, 3, 3, 3))
    with torch.enable_grad():
        assert not cpu_kernels.conv3d_single_applicable(x.requires_grad_(),
                                                        torch.randn(1, 16, 3, 3, 3))
