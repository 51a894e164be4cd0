"""Photometric refinement: a slanted textured plane seen by three cameras, exact images."""

import numpy as np
import torch

from aacvp_cli.inference.photometric import (
    PhotometricConfig,
    match_score,
    photometric_confidence,
    photometric_refine,
)
from aacvp_cli.network.hypotheses import epipolar_depth_step
from tests.geometry.synthetic import (
    intrinsics,
    plane_depth,
    render_plane,
    rigid,
    rotation,
)

H, W = 48, 64
NORMAL, DIST = np.array([0.15, -0.1, 1.0]) / np.linalg.norm([0.15, -0.1, 1.0]), 2.0


def _speckle(x, y):
    """A texture that varies within a 7 x 7 window (about 5 px per period here), aperiodic."""
    return (np.sin(61.0 * x + 2.0 * np.sin(37.0 * y)) * np.cos(47.0 * y + 1.3)
            + 0.7 * np.sin(29.0 * x - 53.0 * y + 0.4) + 0.5 * np.cos(71.0 * x * y + 17.0 * y))


def _scene():
    K = intrinsics(60.0, W, H)
    poses = [rigid(rotation(0.0, 0.03, 0.0), [-0.25, 0.0, 0.0]),
             rigid(rotation(0.02, -0.02, 0.0), [0.2, 0.1, 0.0])]
    ref = render_plane(K, np.eye(4), NORMAL, DIST, H, W, _speckle)
    srcs = [render_plane(K, pose, NORMAL, DIST, H, W, _speckle) for pose in poses]
    truth = plane_depth(K, NORMAL, DIST, H, W)
    as_tensor = lambda a: torch.as_tensor(np.nan_to_num(a), dtype=torch.float32)  # noqa: E731
    return (as_tensor(truth), as_tensor(ref), [as_tensor(s) for s in srcs],
            torch.as_tensor(K), [torch.as_tensor(K)] * 2, [torch.as_tensor(p) for p in poses])


def _one_pixel_step(truth, K, poses):
    return epipolar_depth_step(truth[None], K.float()[None], [K.float()[None]] * 2,
                               [p.float()[None] for p in poses], 1.0)[0]


def test_a_depth_two_pixels_off_returns_to_the_surface():
    truth, ref, srcs, K, Ks, poses = _scene()
    step = _one_pixel_step(truth, K, poses)
    start = truth + 2.0 * step  # two pixels of epipolar motion too far
    refined, kept, _ = photometric_refine(start, ref, srcs, K, Ks, poses)
    inner = kept[8:-8, 8:-8]
    assert inner.float().mean() > 0.9
    error_px = ((refined - truth).abs() / step)[8:-8, 8:-8][inner]
    assert error_px.median() < 0.1 and error_px.quantile(0.95) < 0.3
    assert ((start - truth).abs() / step).min() > 1.9


def test_exact_depth_stays_where_it_is():
    truth, ref, srcs, K, Ks, poses = _scene()
    step = _one_pixel_step(truth, K, poses)
    refined, _, _ = photometric_refine(truth, ref, srcs, K, Ks, poses)
    assert ((refined - truth).abs() / step)[8:-8, 8:-8].median() < 0.05


def test_untextured_and_empty_pixels_keep_the_network_depth():
    truth, ref, srcs, K, Ks, poses = _scene()
    step = _one_pixel_step(truth, K, poses)
    start = truth + 2.0 * step
    start[:, :10] = 0.0  # no depth there
    flat = torch.zeros_like(ref)
    refined, kept, _ = photometric_refine(start, flat, [torch.zeros_like(s) for s in srcs], K, Ks,
                                       poses)
    assert not kept.any() and torch.equal(refined, start)
    refined, kept, _ = photometric_refine(start, ref, srcs, K, Ks, poses)
    assert not kept[:, :10].any() and (refined[:, :10] == 0).all()


def test_the_search_moves_a_depth_at_most_its_reach():
    truth, ref, srcs, K, Ks, poses = _scene()
    step = _one_pixel_step(truth, K, poses)
    cfg = PhotometricConfig(half=4, step_px=0.5)  # reaches 2 px either side, 2.25 with the fit
    start = truth + 6.0 * step
    refined, kept, _ = photometric_refine(start, ref, srcs, K, Ks, poses, cfg)
    moved_px = (refined - start).abs() / _one_pixel_step(start, K, poses)  # its own steps
    assert moved_px.max() <= 2.25 + 1e-3
    assert torch.equal(refined[~kept], start[~kept])


def test_bands_of_rows_give_the_whole_image_result():
    truth, ref, srcs, K, Ks, poses = _scene()
    start = truth + 1.5 * _one_pixel_step(truth, K, poses)
    whole, kept, whole_score = photometric_refine(start, ref, srcs, K, Ks, poses)
    banded, banded_kept, banded_score = photometric_refine(start, ref, srcs, K, Ks, poses,
                                                           band_pixels=5 * W)
    torch.testing.assert_close(banded, whole, rtol=1e-5, atol=1e-6)
    assert torch.equal(banded_kept, kept)
    torch.testing.assert_close(banded_score, whole_score, rtol=1e-5, atol=1e-5)


def test_the_score_is_high_on_the_surface_low_off_it_and_minus_one_without_depth():
    truth, ref, srcs, K, Ks, poses = _scene()
    step = _one_pixel_step(truth, K, poses)
    inner = (slice(8, -8), slice(8, -8))
    on = match_score(truth, ref, srcs, K, Ks, poses)
    off = match_score(truth + 6.0 * step, ref, srcs, K, Ks, poses)
    assert on[inner].median() > 0.9 and off[inner].median() < on[inner].median() - 0.3
    start = truth + 2.0 * step
    start[:, :10] = 0.0
    refined, kept, score = photometric_refine(start, ref, srcs, K, Ks, poses)
    assert (score[:, :10] == -1).all()
    # refined pixels score the best of the search (the input depth is one of its depths),
    # the others what their depth scores
    unrefined = match_score(start, ref, srcs, K, Ks, poses)
    assert (score[kept] >= unrefined[kept]).all() and score[inner][kept[inner]].median() > 0.8
    assert torch.equal(score[~kept], unrefined[~kept])


def test_the_photometric_confidence_rises_with_both_signals_and_stays_in_zero_one():
    network = torch.tensor([0.0, 0.5, 0.9, 0.99, 0.9999, 1.0])
    scores = torch.linspace(-1.0, 1.0, 9)
    conf = photometric_confidence(network[:, None].expand(-1, 9), scores[None].expand(6, -1))
    assert ((conf > 0) & (conf < 1)).all()
    assert (conf.diff(dim=0) >= 0).all() and (conf.diff(dim=1) > 0).all()
    assert conf[0, 0] < 0.01 and conf[-1, -1] > 0.9
    # a pixel the sources do not confirm is doubtful however sure the network is
    assert photometric_confidence(torch.tensor(0.9999), torch.tensor(0.0)) < 0.5
