"""Depth hypotheses: coarse planes, residual planes, and the per-pixel epipolar depth step."""

import numpy as np
import torch

from aacvp_cli.geometry.warping import project_hypotheses, reference_rays, relative_projection
from aacvp_cli.network.hypotheses import (
    coarse_planes,
    epipolar_depth_step,
    residual_planes,
    upsample_depth,
)
from tests.geometry.synthetic import batch, intrinsics, rigid, rotation

H, W = 12, 16


def test_coarse_planes_are_linspace_with_both_ends():
    lo, hi = torch.tensor([1.0, 2.5]), torch.tensor([3.0, 40.0])
    planes = coarse_planes(lo, hi, 48, H, W)
    assert planes.shape == (2, 48, H, W)
    torch.testing.assert_close(planes[:, 0, 3, 5], lo)
    torch.testing.assert_close(planes[:, -1, 3, 5], hi)
    steps = planes[:, 1:, 0, 0] - planes[:, :-1, 0, 0]
    torch.testing.assert_close(steps, ((hi - lo) / 47)[:, None].expand(2, 47))


def test_inverse_depth_planes_are_uniform_in_inverse_depth_with_both_ends():
    lo, hi = torch.tensor([1.0]), torch.tensor([100.0])
    planes = coarse_planes(lo, hi, 32, H, W, inverse=True)[0, :, 0, 0]
    torch.testing.assert_close(planes[[0, -1]], torch.tensor([1.0, 100.0]))
    inverse_steps = torch.diff(1.0 / planes.double())
    torch.testing.assert_close(inverse_steps, inverse_steps[:1].expand(31), rtol=1e-5, atol=0)
    assert (torch.diff(planes) > 0).all()


def test_residual_planes_are_symmetric_and_clamped_positive():
    torch.manual_seed(0)
    depth_up = 2.0 + torch.rand(1, H, W)
    step = 0.01 + 0.05 * torch.rand(1, H, W)
    planes = residual_planes(depth_up, step, 8, torch.tensor([1e-3]))
    assert planes.shape == (1, 8, H, W)
    torch.testing.assert_close(planes + planes.flip(1), 2 * depth_up[:, None].expand_as(planes))
    torch.testing.assert_close(torch.diff(planes, dim=1), step[:, None].expand(1, 7, H, W))
    near = residual_planes(torch.full((1, H, W), 0.02), torch.full((1, H, W), 0.05), 8,
                           torch.tensor([1e-3]))
    assert near.min() == 1e-3 and (near > 0).all()
    assert near[0, -1, 0, 0] == 0.02 + 3.5 * 0.05  # the upper planes are untouched


def test_upsampled_depth_keeps_pixel_centre_ramps():
    # A ramp that is linear in pixel-centre coordinates stays linear after 2x upsampling.
    x = torch.arange(8) + 0.5
    coarse = (1.0 + 0.1 * x).expand(1, 6, 8)
    fine = upsample_depth(coarse, 12, 16)
    expected = 1.0 + 0.1 * (torch.arange(16) + 0.5) / 2
    torch.testing.assert_close(fine[0, 5, 1:-1], expected[1:-1])


def _sources():
    K_ref = intrinsics(120.0, W, H)
    poses = [
        rigid(rotation(0.02, -0.05, 0.01), [-0.3, 0.05, 0.02]),
        rigid(rotation(-0.03, 0.04, -0.02), [0.1, -0.25, 0.08]),
    ]
    K_srcs = [intrinsics(115.0, W + 4, H + 2), intrinsics(126.0, W, H)]
    return K_ref, K_srcs, poses


def _finite_difference_speed(K_ref, K_src, pose, depth, rel=1e-6):
    """|dp_src / dd| by central differences in float64: (1, H, W)."""
    rot, trans = relative_projection(
        torch.as_tensor(K_ref)[None], torch.as_tensor(K_src)[None], torch.as_tensor(pose)[None]
    )
    rays = reference_rays(rot, H, W)
    h = rel * depth
    u1, v1, _ = project_hypotheses(rays, trans, (depth + h)[:, None])
    u0, v0, _ = project_hypotheses(rays, trans, (depth - h)[:, None])
    return torch.hypot(u1 - u0, v1 - v0)[:, 0] / (2 * h)


def test_epipolar_step_matches_finite_difference_projection():
    K_ref, K_srcs, poses = _sources()
    generator = torch.Generator().manual_seed(0)
    depth = 2.0 + torch.rand(1, H, W, generator=generator, dtype=torch.float64)
    pairs = list(zip(K_srcs, poses, strict=True))
    speeds = [_finite_difference_speed(K_ref, k, p, depth) for k, p in pairs]
    for k, p, speed in zip(K_srcs, poses, speeds, strict=True):
        step = epipolar_depth_step(depth.float(), batch(K_ref), [batch(k)], [batch(p)])
        torch.testing.assert_close(step.double(), 1.0 / speed, rtol=1e-4, atol=0)
        assert (step < 0.25 * depth).all()  # the cap is not what the test sees
    both = epipolar_depth_step(depth.float(), batch(K_ref), [batch(k) for k in K_srcs],
                               [batch(p) for p in poses], pixel_interval=2.0)
    expected = (2.0 / speeds[0] + 2.0 / speeds[1]) / 2
    torch.testing.assert_close(both.double(), expected, rtol=1e-4, atol=0)


def test_moving_by_the_step_moves_the_projection_by_the_pixel_interval():
    K_ref, K_srcs, poses = _sources()
    depth = torch.full((1, H, W), 3.0, dtype=torch.float64)
    step = epipolar_depth_step(depth.float(), batch(K_ref), [batch(K_srcs[0])], [batch(poses[0])],
                               pixel_interval=1.5).double()
    rot, trans = relative_projection(*(torch.as_tensor(a)[None] for a in (K_ref, K_srcs[0],
                                                                          poses[0])))
    rays = reference_rays(rot, H, W)
    u0, v0, _ = project_hypotheses(rays, trans, (depth - step / 2)[:, None])
    u1, v1, _ = project_hypotheses(rays, trans, (depth + step / 2)[:, None])
    moved = torch.hypot(u1 - u0, v1 - v0)  # centred: the step is the local (linear) one
    np.testing.assert_allclose(moved.numpy(), 1.5, rtol=0.01)


def test_step_ignores_sources_the_point_is_behind():
    K = intrinsics(50.0, W, H)
    seeing = rigid(np.eye(3), [0.2, 0, 0])
    behind = rigid(rotation(0.0, np.pi, 0.0), [0.0, 0.0, 0.0])  # looks away from the scene
    depth = torch.full((1, H, W), 4.0)
    alone = epipolar_depth_step(depth, batch(K), [batch(K)], [batch(seeing)])
    mixed = epipolar_depth_step(depth, batch(K), [batch(K)] * 2, [batch(seeing), batch(behind)])
    torch.testing.assert_close(mixed, alone)
    nobody = epipolar_depth_step(depth, batch(K), [batch(K)], [batch(behind)])
    torch.testing.assert_close(nobody, 0.01 * depth)  # documented fallback: 1 % of the depth


def test_far_end_beyond_moves_the_far_end_by_plane_spacings_and_stops_at_the_cap():
    from aacvp_cli.network.hypotheses import FAR_END_CAP, far_end_beyond

    far = far_end_beyond(1.0, 2.0, 48, 2.0, inverse=True)
    assert abs((1 / 2.0 - 1 / far) - 2 * (1 / 1.0 - 1 / 2.0) / 47) < 1e-12
    assert abs(far_end_beyond(1.0, 2.0, 48, 2.0, inverse=False) - (2.0 + 2 * 1.0 / 47)) < 1e-12
    # a 20x range: two inverse-depth spacings beyond 1/20 pass 1/depth = 0, so the cap holds
    assert far_end_beyond(1.0, 20.0, 48, 2.0, inverse=True) == FAR_END_CAP * 20.0
    assert far_end_beyond(1.0, 2.0, 48, 0.0, inverse=True) == 2.0


def test_plane_motion_of_a_sideways_baseline_is_focal_times_baseline_times_the_inverse_step():
    # x_src = x_ref + f b / d: from one inverse-depth plane to the next every pixel moves by
    # f b (1/dmin - 1/dmax) / (D - 1), wherever it lands inside the source
    from aacvp_cli.network.hypotheses import coarse_plane_motion

    K = intrinsics(120.0, W, H)
    pose = rigid(np.eye(3), [0.05, 0.0, 0.0])
    planes = coarse_planes(torch.tensor([2.0]), torch.tensor([10.0]), 17, H, W, inverse=True)
    [motion] = coarse_plane_motion(batch(K), [batch(K)], [batch(pose)], [(H, W)], planes)
    assert abs(motion - 120.0 * 0.05 * (1 / 2.0 - 1 / 10.0) / 16) < 1e-4
    # the same baseline in the other direction and a source that looks away change nothing
    behind = rigid(rotation(0.0, np.pi, 0.0), [0.0, 0.0, 0.0])
    mirror = rigid(np.eye(3), [-0.05, 0.0, 0.0])
    [both] = coarse_plane_motion(batch(K), [batch(K)] * 3, [batch(pose), batch(mirror),
                                                            batch(behind)], [(H, W)] * 3, planes)
    assert abs(both - motion) < 1e-4
    assert coarse_plane_motion(batch(K), [batch(K)], [batch(behind)], [(H, W)], planes) == [0.0]
    # a batch: one motion per sample, each its own baseline's
    poses = torch.cat([batch(pose), batch(rigid(np.eye(3), [0.0, 0.1, 0.0]))])
    two = coarse_plane_motion(batch(K).expand(2, 3, 3), [batch(K).expand(2, 3, 3)], [poses],
                              [(H, W)], planes.expand(2, -1, -1, -1))
    assert abs(two[0] - motion) < 1e-4 and abs(two[1] - 2 * motion) < 1e-4


def test_planes_for_motion_refines_the_spacing_in_steps_of_eight_up_to_the_cap():
    from aacvp_cli.network.hypotheses import planes_for_motion

    assert planes_for_motion(0.8, 48, 1.0, 192) == 48  # already fine enough
    assert planes_for_motion(2.0, 48, 1.0, 192) == 96  # 1 + 47 * 2 = 95 -> 96
    assert planes_for_motion(1.1, 48, 1.0, 192) == 56
    assert planes_for_motion(4.2, 48, 1.0, 192) == 192  # capped
    assert planes_for_motion(4.2, 48, 0.0, 192) == 48  # off
    assert planes_for_motion(3.0, 48, 1.0, 32) == 48  # a cap below the count never lowers it


def test_level_hypotheses_add_coarse_planes_only_where_the_sweep_moves_too_far():
    from aacvp_cli.config import DepthConfig
    from aacvp_cli.inference.predict import level_hypotheses
    from aacvp_cli.network.model import LevelInputs

    K = intrinsics(120.0, W, H)
    features = torch.zeros(1, 8, H, W)
    lo, hi = torch.tensor([2.0]), torch.tensor([10.0])

    def planes(baseline: float, target: float) -> int:
        pose = rigid(np.eye(3), [baseline, 0.0, 0.0])
        inputs = LevelInputs(features, [features], batch(K), [batch(K)], [batch(pose)])
        cfg = DepthConfig(inverse_depth=True, plane_motion=target)
        return level_hypotheses(inputs, None, cfg, lo, hi).shape[1]

    # 48 planes: 120 * b * 0.4 / 47 pixels per plane, 0.051 at b = 0.05, 1.02 at b = 1
    assert planes(0.05, 1.0) == 48
    assert planes(1.0, 0.0) == 48
    assert planes(1.0, 0.5) == 8 * int(np.ceil((1 + 47 * 2 * 120 * 0.4 / 47) / 8))
