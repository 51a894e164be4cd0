"""Training samples: geometry survives crops and zooms; losses are scale-free."""

import numpy as np
import pytest
import torch

from aacvp_cli.data.datasets import SampleConfig, cache_scene, load_scene_arrays, make_sample
from aacvp_cli.training.losses import depth_metrics, depth_pyramid, multilevel_loss


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    return load_scene_arrays(cache_scene(cache, 7, 4, (96, 72)))


def test_zoomed_crop_keeps_depth_and_intrinsics_consistent(cached):
    rng = np.random.default_rng(0)
    sample = make_sample(cached, SampleConfig(3, (64, 48), scale_jitter=1.25), rng)
    depth, K = sample["depth"].numpy(), sample["K"][0].numpy().astype(np.float64)
    pose = sample["cam_from_world"][0].numpy().astype(np.float64)
    ref = next(i for i in range(len(cached["images"]))
               if np.allclose(cached["cam_from_world"][i], pose, atol=1e-5))
    v, u = np.mgrid[0:48, 0:64]
    rays = np.linalg.inv(K) @ np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(u.size)])
    cam = rays * depth.ravel()
    K0 = cached["K"][ref]
    uv = K0 @ cam
    px, py = uv[0] / uv[2], uv[1] / uv[2]
    original = cached["depths"][ref][py.astype(int), px.astype(int)]
    agree = np.abs(original - depth.ravel()) < 0.01 * depth.ravel()
    assert agree.mean() > 0.95  # only depth edges may differ by the nearest-pixel choice


def test_sample_has_positive_range_and_sources(cached):
    sample = make_sample(cached, SampleConfig(3, (64, 48)), np.random.default_rng(1))
    assert sample["images"].shape == (3, 3, 48, 64)
    assert 0 < sample["depth_min"] < sample["depth_max"]
    assert sample["images"].min() >= 0 and sample["images"].max() <= 1


def test_visibility_mask_drops_only_pixels_too_few_sources_see(cached):
    rng_state = 3
    full = make_sample(cached, SampleConfig(3, (64, 48), 1.25), np.random.default_rng(rng_state))
    masked = {n: make_sample(cached, SampleConfig(3, (64, 48), 1.25, min_visible=n),
                             np.random.default_rng(rng_state)) for n in (1, 2)}
    known = full["depth"] > 0
    one, two = masked[1]["depth"] > 0, masked[2]["depth"] > 0
    # the same draw: images and cameras unchanged, kept depths untouched
    assert torch.equal(full["images"], masked[1]["images"])
    assert torch.equal(masked[1]["depth"][one], full["depth"][one])
    assert bool((two <= one).all()) and bool((one <= known).all())
    assert 0 < int(two.sum()) < int(one.sum()) < int(known.sum())


def test_visibility_mask_from_a_range_position_spares_the_nearer_pixels(cached):
    """min_visible_from P: pixels nearer than position P of the range (in 1/depth) keep their
    depth; the farther ones are masked exactly as min_visible alone masks them."""
    draw = 3
    full = make_sample(cached, SampleConfig(3, (64, 48), 1.25), np.random.default_rng(draw))
    everywhere = make_sample(cached, SampleConfig(3, (64, 48), 1.25, min_visible=2),
                             np.random.default_rng(draw))
    depth, lo, hi = full["depth"], float(full["depth_min"]), float(full["depth_max"])
    known = depth > 0
    position = (1 / lo - 1 / depth.clamp(min=1e-9)) / (1 / lo - 1 / hi)
    cut = float(position[known].median())
    far = make_sample(cached, SampleConfig(3, (64, 48), 1.25, min_visible=2,
                                           min_visible_from=cut), np.random.default_rng(draw))
    kept, near = far["depth"] > 0, known & (position < cut)
    assert torch.equal(kept[near], known[near])
    assert torch.equal(kept[~near], (everywhere["depth"] > 0)[~near])
    assert int((everywhere["depth"] > 0).sum()) < int(kept.sum()) < int(known.sum())


def test_depth_pyramid_averages_consistent_blocks_and_drops_edges():
    depth = torch.ones(1, 4, 4)
    depth[:, :, 2:] = 2.0
    depth[:, 0, 0] = 0.0
    depth[:, 2:, 1] = 1.5  # an edge inside the lower-left block
    _, coarse = depth_pyramid(depth, 1)
    assert coarse[0, 0, 0] == 0  # a block with a hole is invalid
    assert coarse[0, 0, 1] == 2.0
    assert coarse[0, 1, 0] == 0  # an inconsistent block (depth edge) is invalid
    assert coarse[0, 1, 1] == 2.0


def test_depth_pyramid_keeps_slanted_surfaces():
    """A plane slanted by 2 % per pixel keeps its coarse ground truth (the 1 % rule of sessions
    1-5 dropped it), a 10 % step does not."""
    cols = torch.arange(4.0)
    slanted = (1.0 + 0.02 * cols).expand(1, 4, 4).clone()
    _, coarse = depth_pyramid(slanted, 1)
    assert (coarse > 0).all()
    assert torch.allclose(coarse[0, 0], torch.tensor([1.01, 1.05]))
    step = torch.ones(1, 4, 4)
    step[:, :, 1::2] = 1.1
    _, coarse = depth_pyramid(step, 1)
    assert (coarse == 0).all()


def test_plane_units_follow_the_inverse_planes():
    """Coarse inverse planes: one unit is ``d^2 * Delta(1/d)``; residual levels: their step."""
    from aacvp_cli.training.losses import plane_units

    gt = torch.tensor([[[1.0, 2.0]]])
    lo, hi = torch.tensor([1.0]), torch.tensor([4.0])
    unit = plane_units(gt, None, True, True, lo, hi, coarse_planes=4)
    assert torch.allclose(unit, gt.square() * (1.0 - 0.25) / 3)
    unit = plane_units(gt, None, True, False, lo, hi, coarse_planes=4)
    assert torch.allclose(unit, torch.full_like(gt, 1.0))
    hyp = gt[:, None] + torch.tensor([-1.5, -0.5, 0.5, 1.5])[None, :, None, None] * 0.1
    assert torch.allclose(plane_units(gt, hyp, False, True, lo, hi), torch.full_like(gt, 0.1))
    # planes centred at twice the true depth: one step there is a quarter step at the truth
    assert torch.allclose(plane_units(gt, 2 * hyp, False, True, lo, hi),
                          torch.full_like(gt, 0.2 / 4))


@pytest.mark.parametrize("units", ["planes", "relative", "range"])
def test_loss_is_scale_free_and_metrics_are_exact(units):
    torch.manual_seed(0)
    gt = torch.rand(2, 8, 8) + 1
    pred = gt * 1.02
    lo, hi = torch.tensor([0.5, 0.5]), torch.tensor([3.0, 3.0])
    hyp = gt[:, None] + 0.01 * torch.arange(8.0)[None, :, None, None]  # (B, 8, H, W)
    coarse = [gt[:, ::2, ::2] * 1.02]
    a, _ = multilevel_loss([pred] + coarse, [gt, gt[:, ::2, ::2]], lo, hi, units=units,
                           hypotheses=[hyp, None])
    b, _ = multilevel_loss([pred * 10] + [coarse[0] * 10], [gt * 10, gt[:, ::2, ::2] * 10],
                           lo * 10, hi * 10, units=units, hypotheses=[hyp * 10, None])
    assert torch.allclose(a, b)
    assert a > 0
    metrics = depth_metrics(pred, gt, lo, hi)
    assert metrics["abs_rel"] == pytest.approx(0.02, rel=1e-4)
    assert metrics["within_1pct"] == 0.0


def _with_and_without(cached, seed: int, **augmentation) -> tuple[dict, dict]:
    """The sample of one draw without and with ``augmentation`` (SampleConfig fields); asserts
    that the caller's generator ends in the same state either way (equal batches)."""
    rngs = np.random.default_rng(seed), np.random.default_rng(seed)
    plain = make_sample(cached, SampleConfig(3, (64, 48)), rngs[0])
    changed = make_sample(cached, SampleConfig(3, (64, 48), **augmentation), rngs[1])
    assert rngs[0].random() == rngs[1].random()
    return plain, changed


def test_pose_noise_turns_only_the_sources(cached):
    """--pose-noise: the same draw's images, depth and reference pose; each source turned
    about its centre; the caller's generator ends where it does without noise (a run and its
    control draw the same batches)."""
    exact, noisy = _with_and_without(cached, 5, pose_noise=3.0)
    assert torch.equal(exact["images"], noisy["images"])
    assert torch.equal(exact["depth"], noisy["depth"])
    assert torch.equal(exact["cam_from_world"][0], noisy["cam_from_world"][0])
    for view in (1, 2):
        a, b = (s["cam_from_world"][view].double().numpy() for s in (exact, noisy))
        assert not np.allclose(a, b, atol=1e-7)
        assert np.allclose(-a[:3, :3].T @ a[:3, 3], -b[:3, :3].T @ b[:3, 3], atol=1e-4)


def test_relight_changes_only_the_images_and_not_the_draw(cached):
    """--relight: the same draw's depth, poses and crop; every view's image changes by a
    spatially varying gain (not one factor), stays in [0, 1], and the caller's generator ends
    where it does without it (a run and its control draw the same batches)."""
    plain, lit = _with_and_without(cached, 8, relight=0.3)
    assert torch.equal(plain["depth"], lit["depth"])
    assert torch.equal(plain["cam_from_world"], lit["cam_from_world"])
    assert lit["images"].min() >= 0 and lit["images"].max() <= 1
    for view in range(3):
        a, b = plain["images"][view], lit["images"][view]
        bright = (a > 0.05) & (a < 0.6) & (b < 0.99)  # away from black and from clipping
        ratio = (b[bright] / a[bright]).log()
        assert ratio.abs().mean() > 0.02, "the light changed"
        assert ratio.std() > 0.05, "by a field across the view, not one gain"


def test_relight_gain_grows_with_strength():
    from aacvp_cli.data.datasets import relight

    image = np.full((48, 64, 3), 0.3, np.float32)
    spread = [np.mean([np.abs(np.log(relight(image, s, np.random.default_rng(k)) / 0.3)).mean()
                       for k in range(20)]) for s in (0.05, 0.3)]
    assert spread[0] < 0.5 * spread[1]
    assert np.array_equal(relight(image, 0.0, np.random.default_rng(0)), image)


def test_noisy_source_poses_shift_the_image_by_the_asked_pixels():
    """The root mean square image-centre shift over many draws is the asked size."""
    from aacvp_cli.data.datasets import noisy_source_poses

    rng = np.random.default_rng(6)
    K = np.array([[200.0, 0, 80], [0, 200, 64], [0, 0, 1]])
    poses = np.stack([np.eye(4)] * 2)
    shifts = []
    for _ in range(4000):
        turned = noisy_source_poses(poses, [K, K], 1.5, rng)
        assert np.array_equal(turned[0], poses[0])
        axis_point = turned[1][:3, :3] @ np.array([0.0, 0.0, 1.0])  # the old axis, turned
        uv = K @ axis_point
        shifts.append(np.hypot(uv[0] / uv[2] - 80, uv[1] / uv[2] - 64))
    assert abs(np.sqrt(np.mean(np.square(shifts))) - 1.5) < 0.05


def test_validation_samples_keep_the_callers_visibility_mask(tmp_path):
    """The fixed-reference (validation) dataset drops the jitter but not ``min_visible``:
    the same images and cameras, fewer pixels with depth."""
    from aacvp_cli.data.datasets import CachedSceneDataset

    path = cache_scene(tmp_path, 7, 4, (96, 72))
    full, masked = (CachedSceneDataset([path], SampleConfig(3, (64, 48), min_visible=n),
                                       fixed_reference=True)[0] for n in (0, 1))
    assert torch.equal(full["images"], masked["images"])
    assert torch.equal(full["cam_from_world"], masked["cam_from_world"])
    assert 0 < int((masked["depth"] > 0).sum()) < int((full["depth"] > 0).sum())
