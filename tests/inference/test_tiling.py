"""Tile-by-tile inference equals whole-level inference; tiles cover levels exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aacvp_cli.config import DepthConfig
from aacvp_cli.inference import predict
from aacvp_cli.inference.predict import predict_depth
from aacvp_cli.inference.tiling import (
    ALIGN,
    TILE_MARGIN,
    UNET_RECEPTIVE_RADIUS,
    choose_tile,
    plan_tiles,
    tile_for_budget,
    volume_bytes,
)
from aacvp_cli.network.hypotheses import far_end_beyond
from aacvp_cli.network.regularization import CostRegularizer
from tests.inference.helpers import prepared, rig, view_inputs

HUGE = 1 << 40


def _relative_agreement(a: np.ndarray, b: np.ndarray, tol: float = 1e-4) -> float:
    rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-12)
    return float(np.mean(rel <= tol))


@pytest.mark.parametrize("precision", ["fp32"])
def test_tiled_equals_untiled(precision):
    torch.set_num_threads(1)
    model = prepared(precision)
    images, K, poses = rig(100, 136, views=3)  # padded to 104 x 136 (levels=1 -> multiple 2)
    views = view_inputs(model, images, K, poses, levels=1)
    with torch.inference_mode():
        whole = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=HUGE)
        tiled = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, tile=16)
    assert [t.tiles for t in whole.levels] == [1, 1]
    assert all(t.tiles > 4 for t in tiled.levels), [t.tiles for t in tiled.levels]
    assert whole.depth.shape == (100, 136)
    assert np.all(whole.depth > 0) and whole.depth.std() > 0.05 * whole.depth.mean()
    assert _relative_agreement(tiled.depth, whole.depth) >= 0.999
    np.testing.assert_allclose(tiled.confidence, whole.confidence, atol=1e-4)


def test_tiles_without_margin_would_differ(monkeypatch):
    """The check above can fail: without the margin the stitched depth is off."""
    torch.set_num_threads(1)
    model = prepared("fp32")
    images, K, poses = rig(100, 136, views=3)
    views = view_inputs(model, images, K, poses, levels=1)
    monkeypatch.setattr(predict, "plan_tiles", lambda h, w, core: plan_tiles(h, w, core, 0))
    with torch.inference_mode():
        whole = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=HUGE)
        bare = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, tile=16)
    assert _relative_agreement(bare.depth, whole.depth) < 0.5


def test_budget_tiling_equals_untiled_at_the_finest_level():
    torch.set_num_threads(1)
    model = prepared("fp32")
    images, K, poses = rig(96, 160, views=3, seed=3)
    views = view_inputs(model, images, K, poses, levels=1)
    budget = volume_bytes(100, 100, 8)  # below both levels: 80x48x48 and 160x96x8 voxels
    with torch.inference_mode():
        whole = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=HUGE)
        tiled = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=budget)
    assert all(t.tiles > 1 for t in tiled.levels)
    assert _relative_agreement(tiled.depth, whole.depth) >= 0.999


def test_untiled_prediction_equals_the_network_forward():
    torch.set_num_threads(1)
    model = prepared("fp32")
    images, K, poses = rig(64, 88, views=3, seed=2)
    views = view_inputs(model, images, K, poses, levels=1)
    batch = torch.from_numpy(images).permute(0, 3, 1, 2)[None]
    cfg = DepthConfig().for_network(model.config)  # the default sweep ends beyond the range
    far = far_end_beyond(1.0, 4.0, cfg.coarse_planes, cfg.far_planes, cfg.inverse_depth)
    with torch.inference_mode():
        ours = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=HUGE)
        ref = model(batch, torch.tensor(K, dtype=torch.float32).expand(1, 3, 3, 3),
                    torch.tensor(np.stack(poses), dtype=torch.float32)[None],
                    torch.tensor([1.0]), torch.tensor([far]), levels=1)
    expected = ref["depths"][0][0].numpy()
    kept = (expected >= 0.75 * 1.0) & (expected <= 1.25 * far)  # predict drops the rest
    assert kept.mean() > 0.5
    assert np.all(ours.depth[~kept] == 0) and np.all(ours.confidence[~kept] == 0)
    assert _relative_agreement(ours.depth[kept], expected[kept], 1e-4) >= 0.999
    np.testing.assert_allclose(ours.confidence[kept], ref["confidence"][0].numpy()[kept],
                               atol=1e-4)


def test_unet_receptive_radius_is_what_the_margin_assumes():
    torch.manual_seed(0)
    unet = CostRegularizer(4).eval()
    reach = 0
    for y, x in [(32, 32), (33, 33), (34, 34), (35, 35)]:
        volume = torch.randn(1, 4, 8, 72, 72, requires_grad=True)
        unet(volume)[0, :, y, x].sum().backward()
        rows, cols = torch.nonzero(volume.grad.abs().sum((0, 1, 2)) > 0, as_tuple=True)
        reach = max(reach, int((rows - y).abs().max()), int((cols - x).abs().max()))
    assert reach == UNET_RECEPTIVE_RADIUS
    assert TILE_MARGIN >= reach and TILE_MARGIN % ALIGN == 0


@pytest.mark.parametrize("height,width,core", [(100, 136, 16), (48, 64, 32), (37, 53, 12 + 4)])
def test_tile_cores_partition_the_level(height, width, core):
    cover = np.zeros((height, width), int)
    for tile in plan_tiles(height, width, core):
        assert tile.y0 % ALIGN == 0 and tile.x0 % ALIGN == 0
        assert tile.y0 <= tile.cy0 < tile.cy1 <= tile.y1 <= height
        assert tile.x0 <= tile.cx0 < tile.cx1 <= tile.x1 <= width
        assert tile.cy0 - tile.y0 in (0, TILE_MARGIN) or tile.y0 == 0
        cover[tile.cy0 : tile.cy1, tile.cx0 : tile.cx1] += 1
    assert np.all(cover == 1)


def test_tile_choice_follows_the_budget_and_the_explicit_tile():
    assert choose_tile(120, 160, 48, HUGE) is None
    assert choose_tile(120, 160, 48, HUGE, tile=16) == 16
    assert choose_tile(120, 160, 48, HUGE, tile=200) is None
    budget = volume_bytes(256, 256, 8)
    core = choose_tile(1200, 1600, 8, budget)
    assert core % ALIGN == 0 and volume_bytes(core + 2 * TILE_MARGIN, core + 2 * TILE_MARGIN,
                                              8) <= budget
    assert tile_for_budget(8, 1) >= 16


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_tiled_equals_untiled_on_cuda():
    from aacvp_cli.network.fast_inference import prepare_for_inference
    from tests.inference.helpers import random_model

    model = prepare_for_inference(random_model(0, 30.0), "cuda", "fp32")
    images, K, poses = rig(100, 136, views=3)
    views = view_inputs(model, images, K, poses, levels=1, device=torch.device("cuda"))
    with torch.inference_mode():
        whole = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=HUGE)
        tiled = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, tile=16)
    assert _relative_agreement(tiled.depth, whole.depth) >= 0.999


def _small_rig(seed: int):
    """The fp32 test model and the view inputs of a 3-view 64 x 88 rig (1 level above)."""
    torch.set_num_threads(1)
    model = prepared("fp32")
    images, K, poses = rig(64, 88, views=3, seed=seed)
    return model, view_inputs(model, images, K, poses, levels=1)


def test_a_refine_pass_is_the_finest_level_again_around_the_first_depth(monkeypatch):
    """``refine_passes=1``: one more residual pass at the finest level, whose planes are
    centred on the first pass's depth; it changes the map, and the default config's record
    (hence every earlier run's config hash) does not mention it."""

    model, views = _small_rig(4)
    passes = []
    real_run_level = predict.run_level

    def recording(model, inputs, hypotheses, tiles, residual=False, **options):
        out = real_run_level(model, inputs, hypotheses, tiles, residual, **options)
        passes.append((hypotheses.clone(), out[0].clone()))
        return out

    monkeypatch.setattr(predict, "run_level", recording)
    with torch.inference_mode():
        once = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=HUGE)
        passes.clear()
        twice = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1,
                              DepthConfig(refine_passes=1), budget_bytes=HUGE)
    assert [t.level for t in twice.levels] == [1, 0, 0]
    (_, _), (_, first), (hypotheses, second) = passes
    centre = hypotheses[:, 3:5].mean(1)  # 8 planes symmetric about the previous depth
    np.testing.assert_allclose(centre.numpy(), first.numpy(), rtol=1e-4)
    kept = twice.depth > 0
    np.testing.assert_allclose(twice.depth[kept], second[0].numpy()[kept], rtol=1e-5)
    assert _relative_agreement(once.depth, twice.depth, 1e-3) < 0.9
    assert "refine_passes" not in DepthConfig().to_dict()
    assert DepthConfig(refine_passes=2).to_dict()["refine_passes"] == 2


def test_the_coarse_readout_is_the_mode_expectation_of_the_coarse_level(monkeypatch):
    """``coarse_window``: the coarse level's depth is ``mode_expectation`` of its probabilities
    (tiled or not), the finer levels keep the plain expectation, and 0 is the paper's readout."""
    from aacvp_cli.network.model import mode_expectation

    model, views = _small_rig(5)
    levels = []
    real_estimate = model.estimate_level

    def recording(inputs, hypotheses, residual=False):
        out = real_estimate(inputs, hypotheses, residual)
        levels.append((residual, out))
        return out

    real_run_level = predict.run_level
    stitched = []

    def recording_run(*args, **options):
        out = real_run_level(*args, **options)
        stitched.append(out[0].clone())
        return out

    monkeypatch.setattr(model, "estimate_level", recording)
    monkeypatch.setattr(predict, "run_level", recording_run)
    with torch.inference_mode():
        windowed = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1,
                                 DepthConfig(coarse_window=2), budget_bytes=HUGE)
        (_, coarse), (_, fine) = levels
        torch.testing.assert_close(stitched[0], mode_expectation(coarse.prob,
                                                                 coarse.hypotheses, 2))
        torch.testing.assert_close(stitched[1], fine.depth)
        levels.clear()
        tiled = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1,
                              DepthConfig(coarse_window=2), tile=16)
        plain = predict_depth(model, views[0], views[1:], (1.0, 4.0), 1,
                              DepthConfig(coarse_window=0), budget_bytes=HUGE)
    assert _relative_agreement(tiled.depth, windowed.depth) >= 0.999
    assert _relative_agreement(plain.depth, windowed.depth, 1e-3) < 0.99
    assert "coarse_window" not in DepthConfig().to_dict()


def test_far_planes_move_the_last_coarse_plane_beyond_the_range(monkeypatch):
    """``far_planes``: the coarse sweep ends ``far_end_beyond`` the range's far end (the
    finer levels search around the depth as always); the default is 2, 0 ends at the range."""

    model, views = _small_rig(6)
    coarse = []
    real_run_level = predict.run_level

    def recording(model, inputs, hypotheses, tiles, residual=False, **options):
        if not residual:
            coarse.append(hypotheses[0, :, 0, 0].clone())
        return real_run_level(model, inputs, hypotheses, tiles, residual, **options)

    monkeypatch.setattr(predict, "run_level", recording)
    with torch.inference_mode():
        predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, DepthConfig(far_planes=0),
                      budget_bytes=HUGE)
        predict_depth(model, views[0], views[1:], (1.0, 4.0), 1, budget_bytes=HUGE)  # default 2
    plain, beyond = coarse
    assert plain[-1].item() == pytest.approx(4.0, rel=1e-5)
    assert beyond[-1].item() == pytest.approx(far_end_beyond(1.0, 4.0, 48, 2, True), rel=1e-5)
    assert beyond[0].item() == pytest.approx(1.0, rel=1e-5)
    assert DepthConfig().far_planes == 2.0 and DepthConfig().to_dict()["far_planes"] == 2.0
    assert "far_planes" not in DepthConfig(far_planes=0).to_dict()  # runs made before it
