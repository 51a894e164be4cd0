"""Learned source weights: the plain mean at initialisation, a weighted mean once trained,
the same values through the fused CPU kernel and the tensor code, warm start from a file
without them."""

import pytest
import torch

from aacvp_cli.config import NetworkConfig
from aacvp_cli.network import cpu_kernels
from aacvp_cli.network.cost_volume import build_cost_volume
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.network.source_weights import LOGIT_BOUND, SourceWeighting, peak_features
from tests.network.test_cpu_kernels import _sweep_inputs, needs_kernels


def _trained_weighting(groups: int = 4) -> SourceWeighting:
    weighting = SourceWeighting(groups)
    torch.manual_seed(1)
    torch.nn.init.normal_(weighting.net[-1].weight, std=0.5)
    return weighting


def test_a_new_weighting_is_the_plain_mean(monkeypatch):
    monkeypatch.setattr(cpu_kernels, "usable", lambda *tensors: False)
    inputs = _sweep_inputs()
    plain = build_cost_volume(*inputs, groups=4)
    weighted = build_cost_volume(*inputs, groups=4, source_weighting=SourceWeighting(4))
    torch.testing.assert_close(weighted, plain)


def test_weights_are_a_per_pixel_convex_combination_of_the_sources(monkeypatch):
    monkeypatch.setattr(cpu_kernels, "usable", lambda *tensors: False)
    ref, srcs, K_ref, K_srcs, poses, depth = _sweep_inputs(sources=2)
    weighting = _trained_weighting()
    weighted = build_cost_volume(ref, srcs, K_ref, K_srcs, poses, depth, 4,
                                 source_weighting=weighting)
    alone = [build_cost_volume(ref, [s], K_ref, [k], [p], depth, 4)
             for s, k, p in zip(srcs, K_srcs, poses, strict=True)]
    plain = build_cost_volume(ref, srcs, K_ref, K_srcs, poses, depth, 4)
    # Where both sources see a sample the result lies between the two sources' values ...
    low, high = torch.minimum(*alone), torch.maximum(*alone)
    both = (alone[0] != 0) & (alone[1] != 0)
    assert both.float().mean() > 0.3
    assert (weighted[both] >= low[both] - 1e-5).all()
    assert (weighted[both] <= high[both] + 1e-5).all()
    assert not torch.allclose(weighted[both], plain[both])  # ... and is not their mean
    # The weight is one per reference pixel: the share of source 0 is the same along the ray.
    share = (weighted - alone[1]) / (alone[0] - alone[1])
    spread = torch.where(both & ((alone[0] - alone[1]).abs() > 1e-2), share, torch.nan)
    per_ray = spread.nanmean(dim=(1, 2), keepdim=True)
    assert torch.nanmean((spread - per_ray).abs()) < 1e-3


@needs_kernels
def test_fused_kernel_weights_the_sources_as_the_tensor_code_does(monkeypatch):
    inputs = _sweep_inputs()
    weighting = _trained_weighting()
    with torch.inference_mode():
        fused = build_cost_volume(*inputs, groups=4, source_weighting=weighting)
        monkeypatch.setattr(cpu_kernels, "usable", lambda *tensors: False)
        reference = build_cost_volume(*inputs, groups=4, source_weighting=weighting)
    assert torch.isclose(fused, reference, rtol=1e-4, atol=1e-4).float().mean() > 0.999


def test_peak_features_are_scale_free_and_the_logits_bounded():
    gen = torch.Generator().manual_seed(0)
    corr = torch.randn(2, 4, 8, 5, 6, generator=gen)
    mask = (torch.rand(2, 8, 5, 6, generator=gen) > 0.2).float()
    corr = corr * mask[:, None]
    torch.testing.assert_close(peak_features(corr, mask), peak_features(7.0 * corr, mask))
    assert peak_features(corr, mask)[:, -1].max() <= 1.0
    weighting = SourceWeighting(4)
    torch.nn.init.normal_(weighting.net[-1].weight, std=100.0)
    logits = weighting(corr, mask)
    assert logits.shape == (2, 1, 1, 5, 6)
    assert logits.abs().max() <= LOGIT_BOUND


def test_source_weights_need_the_gwc_volume():
    with pytest.raises(ValueError, match="gwc"):
        NetworkConfig(cost_mode="variance", source_weights=True)
    assert AACVPMVSNet(NetworkConfig()).source_weighting is None
    model = AACVPMVSNet(NetworkConfig(source_weights=True))
    assert any(k.startswith("source_weighting.") for k in model.state_dict())


def test_a_prepared_model_with_source_weights_matches_the_eval_model():
    from aacvp_cli.network.fast_inference import prepare_for_inference
    from tests.network.helpers import sideways_batch

    torch.manual_seed(0)
    model = AACVPMVSNet(NetworkConfig(source_weights=True)).eval()
    torch.nn.init.normal_(model.source_weighting.net[-1].weight, std=0.5)
    prepared = prepare_for_inference(model, "cpu", "fp32")
    inputs = sideways_batch(48, 72, focal=60.0, v=3)
    with torch.inference_mode():
        ref = model(*inputs, levels=1)
        out = prepared(*inputs, levels=1)
    for a, b in zip(out["depths"], ref["depths"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_gradients_stay_finite_on_rays_no_source_sees():
    weighting = _trained_weighting()
    corr = torch.zeros(1, 4, 6, 3, 4, requires_grad=True)  # flat: rms 0, peak = mean
    mask = torch.zeros(1, 6, 3, 4)
    mask[..., :2] = 1.0
    weighting(corr * mask[:, None], mask).sum().backward()
    assert torch.isfinite(corr.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in weighting.parameters())
