"""The photometric loss is zero at the exact depth and grows with a depth error."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from aacvp_cli.training.photometric import photometric_loss, smoothness_loss, ssim


def _plane_pair(shift_px: int = 4, depth: float = 2.0, focal: float = 50.0):
    """A textured fronto-parallel plane at ``depth`` seen by a reference and two sources
    translated sideways so the plane moves by exactly +-``shift_px`` pixels (an integer shift
    of the reference image: ``u_src = u_ref + f t / Z``)."""
    h, w = 48, 64
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.random((h, w + 2 * shift_px, 3)).astype(np.float32),
                               (0, 0), 1.5)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    ref = texture[:, shift_px : shift_px + w]
    # source one (t_x = -b): u_src = u_ref - shift, so src(u) = ref(u + shift)
    src_left = texture[:, 2 * shift_px : 2 * shift_px + w]
    src_right = texture[:, 0:w]
    images = torch.from_numpy(np.stack([ref, src_left, src_right])).permute(0, 3, 1, 2)[None]
    K = torch.tensor([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]]).expand(1, 3, 3, 3)
    poses = torch.eye(4).repeat(1, 3, 1, 1)
    baseline = shift_px * depth / focal
    poses[0, 1, 0, 3] = -baseline  # cam_from_world: x_src = x_ref - b -> u moves by -f b / Z
    poses[0, 2, 0, 3] = baseline
    return images.float().contiguous(), K.contiguous(), poses, torch.full((1, h, w), depth)


def test_zero_at_the_exact_depth_and_growing_with_the_error():
    images, K, poses, depth = _plane_pair()
    exact, valid = photometric_loss(images, K, poses, depth)
    assert float(exact) < 1e-5
    assert valid.float().mean() > 0.9  # each pixel is seen by one source at least
    errors = [float(photometric_loss(images, K, poses, depth * f)[0])
              for f in (1.02, 1.1, 1.3)]
    assert 1e-4 < errors[0] < errors[1] < errors[2]


def test_gradient_points_towards_the_true_depth():
    images, K, poses, depth = _plane_pair()
    guess = (depth * 1.05).requires_grad_(True)
    loss, _ = photometric_loss(images, K, poses, guess)
    loss.backward()
    assert float(guess.grad.sum()) > 0  # too far: the loss falls as depth decreases


def test_occlusion_in_one_source_is_not_punished():
    images, K, poses, depth = _plane_pair()
    occluded = images.clone()
    occluded[0, 1, :, 10:30, 10:30] = 0.0  # something in front of the plane in source one
    loss, _ = photometric_loss(occluded, K, poses, depth)
    assert float(loss) < 1e-5 + 0.01  # the other source explains those pixels


def test_ssim_and_smoothness_basics():
    x = torch.rand(1, 3, 16, 16)
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-4)
    image = torch.rand(1, 3, 16, 16)
    flat = torch.full((1, 16, 16), 3.0)
    assert float(smoothness_loss(flat, image)) == 0.0
    bumpy = flat + torch.rand(1, 16, 16)
    assert float(smoothness_loss(bumpy, image)) > 0
    assert torch.isclose(smoothness_loss(bumpy * 7, image), smoothness_loss(bumpy, image))
