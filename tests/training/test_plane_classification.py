"""The coarse planes' cross-entropy (training/losses.py: plane_classification_loss)."""

import math

import pytest
import torch

from aacvp_cli.network.hypotheses import coarse_planes
from aacvp_cli.training.losses import plane_classification_loss


def _setup(inverse: bool, num: int = 8):
    lo, hi = torch.tensor([1.0]), torch.tensor([5.0])
    planes = coarse_planes(lo, hi, num, 2, 3, inverse)  # (1, D, 2, 3)
    return lo, hi, planes


def _one_hot(index: torch.Tensor, num: int) -> torch.Tensor:
    """(B, H, W) plane indices -> (B, D, H, W) probabilities."""
    return torch.nn.functional.one_hot(index, num).permute(0, 3, 1, 2).float()


@pytest.mark.parametrize("inverse", [True, False])
def test_a_sharp_mode_on_the_true_plane_costs_nothing(inverse):
    lo, hi, planes = _setup(inverse)
    index = torch.tensor([[[0, 3, 7], [2, 5, 6]]])
    target = planes.gather(1, index[:, None])[:, 0]  # depths exactly on planes
    loss = plane_classification_loss(_one_hot(index, 8), target, lo, hi, inverse)
    assert float(loss) == pytest.approx(0.0, abs=1e-3)
    wrong = plane_classification_loss(_one_hot((index + 1) % 8, 8), target, lo, hi, inverse)
    assert float(wrong) > 10.0  # log(1e-8) clamp: about 18 nats


def test_between_two_planes_the_target_splits_and_its_expectation_is_the_depth():
    lo, hi, planes = _setup(True)
    inv = 1.0 / planes[0, :, 0, 0]
    # 30 % of the way from plane 2 to plane 3 in inverse depth
    depth = 1.0 / (inv[2] + 0.3 * (inv[3] - inv[2]))
    target = torch.full((1, 2, 3), float(depth))
    best = torch.zeros(1, 8, 2, 3)
    best[:, 2], best[:, 3] = 0.7, 0.3
    entropy = -(0.7 * math.log(0.7) + 0.3 * math.log(0.3))
    assert float(plane_classification_loss(best, target, lo, hi)) == pytest.approx(entropy,
                                                                                  abs=1e-4)
    # any other split of the same two planes costs more; so does one sharp mode
    for share in (0.5, 0.9, 1.0):
        other = torch.zeros(1, 8, 2, 3)
        other[:, 2], other[:, 3] = share, 1.0 - share
        other = other.clamp(min=1e-8)
        assert float(plane_classification_loss(other, target, lo, hi)) > entropy + 1e-3
    # the two-hot target's expectation in inverse depth is the true depth
    expected_inv = 0.7 * inv[2] + 0.3 * inv[3]
    assert float(1.0 / expected_inv) == pytest.approx(float(depth), rel=1e-5)


def test_unknown_pixels_are_ignored_and_out_of_range_depths_clamp_to_the_end_planes():
    lo, hi, planes = _setup(True)
    prob = torch.full((1, 8, 2, 3), 1.0 / 8)
    nothing = plane_classification_loss(prob, torch.zeros(1, 2, 3), lo, hi)
    assert float(nothing) == 0.0
    target = torch.zeros(1, 2, 3)
    target[0, 0, 0] = 100.0  # beyond depth_max: the last plane
    target[0, 1, 2] = 0.5  # nearer than depth_min: the first plane
    sharp = torch.zeros(1, 8, 2, 3).clamp(min=1e-8)
    sharp[0, 7, 0, 0], sharp[0, 0, 1, 2] = 1.0, 1.0
    assert float(plane_classification_loss(sharp, target, lo, hi)) == pytest.approx(0.0,
                                                                                   abs=1e-3)


def test_padded_levels_are_cropped_to_the_ground_truth():
    lo, hi, planes = _setup(True)
    index = torch.tensor([[[1, 4, 6], [0, 2, 3]]])
    target = planes.gather(1, index[:, None])[:, 0]
    prob = torch.nn.functional.pad(_one_hot(index, 8), (0, 1, 0, 2), value=0.125)
    assert float(plane_classification_loss(prob, target, lo, hi)) == pytest.approx(0.0,
                                                                                  abs=1e-4)
