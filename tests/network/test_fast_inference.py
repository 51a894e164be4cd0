"""prepare_for_inference and the fast layers compute the same function as the eval model."""

import copy

import pytest
import torch

from aacvp_cli.network import cpu_kernels
from aacvp_cli.network.attention import LocalSelfAttention
from aacvp_cli.network.checkpoint import save_checkpoint
from aacvp_cli.network.cost_volume import group_correlation
from aacvp_cli.network.fast_inference import (
    bf16_native,
    bf16_supported,
    prepare_for_inference,
    resolve_precision,
)
from aacvp_cli.network.fast_layers import (
    FastCostRegularizer,
    FastLocalSelfAttention,
    onednn_available,
)
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.network.regularization import ConvBnReLU3d
from tests.inference.helpers import random_model
from tests.network.helpers import sideways_batch


def _model() -> AACVPMVSNet:
    return random_model(seed=0)  # non-trivial BatchNorm statistics, so folding matters


def _inputs(h=48, w=72, v=3):
    return sideways_batch(h, w, focal=60.0, v=v)


@pytest.mark.parametrize("heads", [1, 2])
def test_fast_attention_is_bitwise_the_reference(heads, monkeypatch):
    monkeypatch.setattr(cpu_kernels, "usable", lambda *tensors: False)  # the tensor code
    torch.manual_seed(heads)
    reference = LocalSelfAttention(16, 16, 3, heads).eval()
    fast = copy.deepcopy(reference)
    fast.__class__ = FastLocalSelfAttention
    x = torch.randn(2, 16, 13, 21)
    with torch.inference_mode():
        assert torch.equal(fast(x), reference(x))
    x.requires_grad_(True)
    fast(x).square().sum().backward()  # with autograd it falls back to the reference code
    assert x.grad is not None and fast.rel_row.grad is not None


def test_fast_regularizer_and_inplace_correlation_are_bitwise_the_reference():
    reference = _model().regularizer
    fast = copy.deepcopy(reference)
    fast.__class__ = FastCostRegularizer
    volume = torch.randn(1, 4, 6, 10, 13)  # not multiples of 4: the padding path
    ref, warped = torch.randn(2, 16, 10, 13), torch.randn(2, 16, 6, 10, 13)
    with torch.inference_mode():
        assert torch.equal(fast(volume), reference(volume))
        expected = group_correlation(ref, warped, 4)
        assert torch.equal(group_correlation(ref, warped.clone(), 4, inplace=True), expected)


def test_prepared_fp32_model_matches_the_eval_model():
    model = _model()
    state_before = {k: v.clone() for k, v in model.state_dict().items()}
    prepared = prepare_for_inference(model, "cpu", "fp32")
    with torch.inference_mode():
        ref = model(*_inputs(), levels=1)
        out = prepared(*_inputs(), levels=1)
    for a, b in zip(out["depths"], ref["depths"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["confidence"], ref["confidence"], rtol=1e-4, atol=1e-4)
    # The original is untouched: still BatchNorm, same weights, same modules.
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in state_before.items())
    assert type(model.regularizer.conv0) is ConvBnReLU3d
    assert prepared.amp_dtype is None and prepared.channels_last
    assert not any(p.requires_grad for p in prepared.parameters())
    assert type(prepared.regularizer) is FastCostRegularizer
    if onednn_available():
        assert type(prepared.regularizer.conv0).__name__ == "FusedConvReLU3d"
    # Parameter names survive (the fold only drops the BatchNorm entries).
    ours = {k for k in prepared.state_dict()}
    assert "regularizer.conv0.0.weight" in ours and "features.attention.rel_row" in ours


@pytest.mark.skipif(not bf16_supported("cpu"), reason="this CPU's oneDNN runs no bfloat16 "
                    "convolutions (AVX2 only)")
def test_bf16_inference_stays_close_to_fp32():
    model = _model()
    fp32 = prepare_for_inference(model, "cpu", "fp32")
    bf16 = prepare_for_inference(model, "cpu", "bf16")
    assert bf16.amp_dtype == torch.bfloat16
    images = torch.rand(2, 3, 32, 48)
    volume = torch.randn(1, 4, 16, 24, 32) * 0.2
    with torch.inference_mode():
        feats32 = fp32.pyramid_features(images, 1)
        feats16 = bf16.pyramid_features(images, 1)
        assert all(f.dtype == torch.float32 for f in feats16)  # features leave as float32
        for a, b in zip(feats16, feats32, strict=True):
            assert (a - b).abs().max() < 0.1 * b.std()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            logits16 = bf16.regularizer(volume).float()
        logits32 = fp32.regularizer(volume)
        assert (logits16 - logits32).abs().max() < 0.2 * logits32.std()
        assert (logits16.argmax(1) == logits32.argmax(1)).float().mean() > 0.9
        out = bf16(*_inputs(), levels=1)
    depth = out["depths"][0]
    assert depth.dtype == torch.float32 and torch.isfinite(depth).all()
    assert ((depth >= 1.0 - 1e-3) & (depth <= 4.0 + 1e-3)).all()


def test_precision_auto_and_errors():
    model = AACVPMVSNet()
    auto = prepare_for_inference(model, "cpu", "auto")
    assert auto.amp_dtype == (torch.bfloat16 if bf16_native("cpu") else None)
    with pytest.raises(ValueError, match="precision"):
        prepare_for_inference(model, "cpu", "fp16")


def test_a_prepared_model_is_not_saved_as_a_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="prepared for inference"):
        save_checkpoint(tmp_path / "w.pt", prepare_for_inference(AACVPMVSNet(), "cpu", "fp32"))


def test_bf16_where_the_device_cannot_run_it_is_an_input_error(monkeypatch):
    from aacvp_cli.errors import InputError
    from aacvp_cli.network import fast_inference

    monkeypatch.setattr(fast_inference, "bf16_supported", lambda device: False)
    monkeypatch.setattr(fast_inference, "bf16_native", lambda device: False)
    with pytest.raises(InputError, match="--precision bf16"):
        resolve_precision("bf16", "cpu")
    assert resolve_precision("auto", "cpu") is None and resolve_precision("fp32", "cpu") is None
