"""Shared pieces of the network tests: a small batch of views for whole-network forwards."""

from __future__ import annotations

import torch


def sideways_batch(h: int, w: int, focal: float, v: int = 3, device="cpu"):
    """``(images, K, cam_from_world, depth_min, depth_max)`` of one sample on ``device``: ``v``
    random (h, w) images (seed 1), cameras of focal length ``focal`` shifted sideways by 0.15
    to alternate sides, depths 1 to 4."""
    torch.manual_seed(1)
    images = torch.rand(1, v, 3, h, w)
    K = torch.tensor([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]]).expand(1, v, 3, 3).clone()
    poses = torch.eye(4).expand(1, v, 4, 4).clone()
    for s in range(1, v):
        poses[:, s, 0, 3] = 0.15 * (-1) ** s
    args = (images, K, poses, torch.tensor([1.0]), torch.tensor([4.0]))
    return tuple(a.to(device) for a in args)
