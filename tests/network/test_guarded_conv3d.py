"""Guarded bf16 3D convolutions: same gradients as autograd, and a NaN or wrong weight
gradient repaired."""

import pytest
import torch
from torch import nn

from aacvp_cli.network import guarded_conv3d
from aacvp_cli.network.fast_inference import bf16_supported
from aacvp_cli.network.guarded_conv3d import conv3d
from aacvp_cli.network.regularization import CostRegularizer


def _grads(module, x, guarded):
    module.zero_grad()
    x = x.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv3d(module, x) if guarded else module(x)
    (y.float() ** 2).sum().backward()
    return y.float(), x.grad, module.weight.grad.clone()


@pytest.mark.parametrize("module", [
    nn.Conv3d(8, 16, 3, stride=2, padding=1, bias=False),
    nn.Conv3d(8, 4, 3, padding=1),
    nn.ConvTranspose3d(8, 4, 3, stride=2, padding=1, output_padding=1, bias=False),
])
def test_guarded_convolution_matches_autograd(module):
    torch.manual_seed(0)
    x = torch.randn(3, 8, 4, 12, 16)
    y_ref, gx_ref, gw_ref = _grads(module, x, guarded=False)
    y, gx, gw = _grads(module, x, guarded=True)
    assert torch.allclose(y, y_ref, rtol=1e-2, atol=1e-2)
    assert torch.allclose(gx.float(), gx_ref.float(), rtol=2e-2, atol=2e-2)
    assert (gw - gw_ref).norm() / gw_ref.norm() < 2e-2


def _corrupted_run(monkeypatch, corrupt):
    """Gradients of a guarded convolution whose weight-gradient strategies are passed through
    ``corrupt(result, level)``; returns (the reference gradient, a function running one
    guarded step and returning its weight gradient, the list of strategies tried)."""
    torch.manual_seed(0)
    module = nn.Conv3d(8, 16, 3, padding=1, bias=False)
    x = torch.randn(2, 8, 4, 12, 16)
    _, _, gw_ref = _grads(module, x, guarded=False)
    real = guarded_conv3d._weight_grad
    levels = []

    def corrupted(grad_out, inp, weight, params, level):
        levels.append(level)
        return corrupt(real(grad_out, inp, weight, params, level), level)

    monkeypatch.setattr(guarded_conv3d, "_weight_grad", corrupted)
    monkeypatch.setattr(guarded_conv3d, "_START_LEVEL", {})
    return gw_ref, lambda: _grads(module, x, guarded=True)[2], levels


def test_a_non_finite_weight_gradient_is_recomputed_per_sample_and_remembered(monkeypatch):
    gw_ref, step, levels = _corrupted_run(
        monkeypatch, lambda result, level: result * float("nan") if level == 0 else result)
    gw = step()
    assert levels == [2, 0, 1]  # float32 first (the check), the batched result failed, the
    # per-sample one agreed and was used
    assert torch.isfinite(gw).all() and (gw - gw_ref).norm() / gw_ref.norm() < 2e-2
    levels.clear()
    step()
    assert levels == [1]  # remembered for this shape: no second failing batched kernel


def test_inference_and_float32_take_the_plain_module():
    module = nn.Conv3d(4, 4, 3, padding=1)
    x = torch.randn(1, 4, 4, 8, 8)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert not guarded_conv3d.needs_guard(x)
    assert not guarded_conv3d.needs_guard(x.requires_grad_())  # no autocast
    assert torch.equal(conv3d(module, x), module(x))


@pytest.mark.skipif(not bf16_supported("cpu"), reason="this CPU runs no bfloat16 (AVX2 only): "
                    "bf16 training is refused here, and the slow fallback took 80 s")
def test_regularizer_trains_with_finite_gradients_at_the_training_batch_shape():
    # The shape at which oneDNN's AMX bf16 weight-gradient kernel returned NaN (batch 4,
    # 160x128, 8 hypotheses): every parameter gradient must be finite on any CPU.
    torch.manual_seed(0)
    torch.set_num_threads(2)
    reg = CostRegularizer(4).train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = reg(torch.randn(4, 4, 8, 128, 160))
    (logits.float() ** 2).mean().backward()
    bad = [n for n, p in reg.named_parameters() if not torch.isfinite(p.grad).all()]
    assert bad == []


def test_a_finite_but_wrong_weight_gradient_is_caught_on_first_use(monkeypatch):
    gw_ref, step, levels = _corrupted_run(
        monkeypatch,
        lambda result, level: result + 1e3 * torch.randn_like(result) if level < 2 else result)
    gw = step()
    assert levels == [2, 0, 1]  # neither bf16 result agreed with float32: float32 kept
    assert (gw - gw_ref).norm() / gw_ref.norm() < 2e-2
    levels.clear()
    step()
    assert levels == [2]


@pytest.mark.parametrize("channels_last", [False, True])
def test_depth_two_volumes_get_the_float32_weight_gradient(channels_last, monkeypatch):
    # oneDNN's bf16 weight gradient was garbage (up to 1e35) for every volume of depth 2 on the
    # avx512_bf16 EPYC: the U-Net's deepest level on the 8-plane residual volumes.
    monkeypatch.setattr(guarded_conv3d, "_START_LEVEL", {})
    torch.manual_seed(0)
    conv = nn.Conv3d(16, 16, 3, padding=1, bias=False)
    fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
    x = torch.randn(2, 16, 2, 16, 20).relu().contiguous(memory_format=fmt)
    g = torch.randn(2, 16, 2, 16, 20)
    # oracle: the depth padding made explicit, float64
    x64, w64 = x.double(), conv.weight.detach().double().requires_grad_()
    y64 = nn.functional.conv3d(nn.functional.pad(x64, (0, 0, 0, 0, 1, 1)), w64, padding=(0, 1, 1))
    (oracle,) = torch.autograd.grad(y64, w64, g.double())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv3d(conv, x.requires_grad_())
    (gw,) = torch.autograd.grad(y, conv.weight, g.to(y.dtype))
    error = (gw.double() - oracle).abs().max() / oracle.abs().max()
    assert error < guarded_conv3d.AGREEMENT
