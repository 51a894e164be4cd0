"""Plane-sweep warping against analytic cases and OpenCV.

Convention under test: COLMAP pixel centres (``x + 0.5``), ``2u/W - 1`` normalisation and
``grid_sample(align_corners=False)``.
"""

import cv2
import numpy as np
import torch

from aacvp_cli.geometry.warping import (
    project_hypotheses,
    reference_rays,
    relative_projection,
    warp_features,
)
from tests.geometry.synthetic import (
    batch,
    intrinsics,
    plane_depth,
    render_plane,
    rigid,
    rotation,
)

H, W = 48, 64


def _warp(image: np.ndarray, K_ref, K_src, src_from_ref, depth: np.ndarray):
    """Warp a (Hs, Ws) numpy image with per-pixel depth (H, W): (H, W) values and mask."""
    src = torch.as_tensor(image, dtype=torch.float32)[None, None]
    warped, mask = warp_features(
        src, batch(K_ref), batch(K_src), batch(src_from_ref),
        torch.as_tensor(depth, dtype=torch.float32)[None, None],
    )
    return warped[0, 0, 0].numpy(), mask[0, 0].numpy()


def test_fronto_parallel_shift_is_exactly_f_t_over_d():
    f, tx = 80.0, 0.25
    K = intrinsics(f, W, H)
    rot, trans = relative_projection(batch(K), batch(K), batch(rigid(np.eye(3), [tx, 0, 0])))
    rays = reference_rays(rot, H, W)
    depths = torch.tensor([2.0, 5.0, 10.0, 40.0])
    u, v, z = project_hypotheses(rays, trans, depths.view(1, -1, 1, 1).expand(1, 4, H, W))
    ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    for i, d in enumerate(depths):
        torch.testing.assert_close(u[0, i] - xs, torch.full((H, W), f * tx / d), atol=1e-4, rtol=0)
        torch.testing.assert_close(v[0, i], ys, atol=1e-4, rtol=0)
        torch.testing.assert_close(z[0, i], torch.full((H, W), float(d)))


def test_integer_shift_samples_exact_pixels_and_masks_the_outside():
    # f * t / d = 80 * 0.25 / 5 = 4 pixels: sampling lands on pixel centres exactly.
    K = intrinsics(80.0, W, H)
    image = np.random.default_rng(0).random((H, W)).astype(np.float32)
    warped, mask = _warp(image, K, K, rigid(np.eye(3), [0.25, 0, 0]), np.full((H, W), 5.0))
    np.testing.assert_allclose(warped[:, : W - 4], image[:, 4:], atol=1e-6)
    assert mask[:, : W - 4].all()
    assert not mask[:, W - 4 :].any()


def _two_view_plane():
    K_ref, K_src = intrinsics(70.0, W, H), intrinsics(66.0, W + 8, H + 4)
    src_from_ref = rigid(rotation(0.03, -0.06, 0.02), [-0.35, 0.08, 0.05])
    normal = np.array([0.15, -0.1, 1.0])
    normal /= np.linalg.norm(normal)
    return K_ref, K_src, src_from_ref, normal, 3.0


def test_warping_at_the_true_plane_reproduces_the_reference():
    K_ref, K_src, src_from_ref, normal, dist = _two_view_plane()
    ref = render_plane(K_ref, np.eye(4), normal, dist, H, W)
    src = render_plane(K_src, src_from_ref, normal, dist, H + 4, W + 8)
    depth = plane_depth(K_ref, normal, dist, H, W)
    warped, mask = _warp(src, K_ref, K_src, src_from_ref, depth)
    assert 0.6 < mask.mean() < 1.0  # part of the reference is outside the source image
    inner = mask & np.pad(np.ones((H - 2, W - 2), bool), 1)
    error = np.abs(warped - ref)[inner]
    assert error.mean() < 0.012 and error.max() < 0.05  # bilinear interpolation error only
    wrong, wrong_mask = _warp(src, K_ref, K_src, src_from_ref, depth * 1.15)
    assert np.abs(wrong - ref)[wrong_mask & inner].mean() > 10 * error.mean()


def test_mask_is_exactly_the_in_front_and_inside_projections():
    K_ref, K_src, src_from_ref, normal, dist = _two_view_plane()
    depth = plane_depth(K_ref, normal, dist, H, W)
    _, mask = _warp(np.zeros((H + 4, W + 8)), K_ref, K_src, src_from_ref, depth)
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    points = np.linalg.inv(K_ref) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    points = points * depth.ravel()
    cam = src_from_ref[:3, :3] @ points + src_from_ref[:3, 3:4]
    uv = (K_src @ cam)[:2] / cam[2]
    expected = (cam[2] > 0) & (uv[0] >= 0) & (uv[0] <= W + 8) & (uv[1] >= 0) & (uv[1] <= H + 4)
    np.testing.assert_array_equal(mask.ravel(), expected)


def test_samples_behind_the_source_camera_are_masked():
    K = intrinsics(60.0, W, H)
    # The source sits 5 m in front of the reference, looking the same way: a plane at 2 m is
    # behind it, one at 8 m is 3 m in front of it (only its centre projects into the image).
    src_from_ref = batch(rigid(np.eye(3), [0, 0, -5.0]))
    depth = torch.tensor([2.0, 8.0]).view(1, 2, 1, 1).expand(1, 2, H, W)
    _, mask = warp_features(torch.ones(1, 1, H, W), batch(K), batch(K), src_from_ref, depth)
    assert not mask[0, 0].any()
    assert mask[0, 1, H // 2, W // 2] and not mask[0, 1].all()


def test_a_camera_looking_away_sees_nothing():
    # Rotated by 180 degrees about y at the reference centre: dividing by the (negative) z
    # would mirror every point back into the image; all samples must be masked instead.
    K = intrinsics(60.0, W, H)
    src_from_ref = batch(rigid(rotation(0.0, np.pi, 0.0), [0, 0, 0]))
    depth = torch.linspace(1.0, 9.0, 5).view(1, 5, 1, 1).expand(1, 5, H, W)
    _, mask = warp_features(torch.ones(1, 1, H, W), batch(K), batch(K), src_from_ref, depth)
    assert not mask.any()


def test_opencv_warp_perspective_agrees_with_the_plane_homography():
    K_ref, K_src, src_from_ref, normal, dist = _two_view_plane()
    rng = np.random.default_rng(1)
    src = cv2.GaussianBlur(rng.random((H + 4, W + 8)).astype(np.float32), (0, 0), 2.0)
    src = (src - src.mean()) / src.std()
    depth = plane_depth(K_ref, normal, dist, H, W)
    warped, mask = _warp(src, K_ref, K_src, src_from_ref, depth)
    # Plane homography ref -> src in our pixel frame: K_s (R + t n^T / d) K_r^-1.
    rot, trans = src_from_ref[:3, :3], src_from_ref[:3, 3:4]
    homography = K_src @ (rot + trans @ normal[None] / dist) @ np.linalg.inv(K_ref)
    to_ours = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])  # OpenCV centres are integers

    def opencv(h):
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        return cv2.warpPerspective(src, h, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)

    inner = mask & np.pad(np.ones((H - 4, W - 4), bool), 2)
    error = np.abs(opencv(np.linalg.inv(to_ours) @ homography @ to_ours) - warped)[inner]
    naive = np.abs(opencv(homography) - warped)[inner]  # forgetting the half-pixel shift
    assert error.max() < 1e-4
    assert naive.mean() > 1e-2  # the half-pixel convention matters


def test_world_to_pixels_matches_opencv_project_points():
    """The one world-to-pixel projection against cv2.projectPoints (no distortion); OpenCV's
    pixel origin is the same corner, so COLMAP and OpenCV pixels agree with the same K."""
    import cv2
    import numpy as np

    from aacvp_cli.geometry.camera import world_to_pixels

    rng = np.random.default_rng(3)
    rvec = rng.normal(size=3) * 0.3
    rotation, _ = cv2.Rodrigues(rvec)
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3], cam_from_world[:3, 3] = rotation, [0.2, -0.1, 4.0]
    K = np.array([[500.0, 0, 320.5], [0, 480.0, 240.25], [0, 0, 1]])
    points = rng.uniform(-1, 1, size=(50, 3))
    uv, z = world_to_pixels(points, K, cam_from_world)
    expected, _ = cv2.projectPoints(points, rvec, cam_from_world[:3, 3], K, None)
    np.testing.assert_allclose(uv, expected[:, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(z, (points @ rotation.T + cam_from_world[:3, 3])[:, 2])
