"""Behaviour of the whole network: size, shapes, gradients, determinism, checkpoints."""

import torch

from aacvp_cli.config import NetworkConfig
from aacvp_cli.network.checkpoint import load_model, save_checkpoint
from aacvp_cli.network.model import AACVPMVSNet

PUBLISHED_PARAMETERS = 544_897


def _inputs(b=1, v=3, h=64, w=80):
    torch.manual_seed(0)
    images = torch.rand(b, v, 3, h, w)
    K = torch.tensor([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]]).expand(b, v, 3, 3).clone()
    poses = torch.eye(4).expand(b, v, 4, 4).clone()
    for s in range(1, v):
        poses[:, s, 0, 3] = 0.1 * (-1) ** s
    return images, K, poses, torch.full((b,), 1.0), torch.full((b,), 3.0)


def test_parameter_count_matches_the_paper():
    count = sum(p.numel() for p in AACVPMVSNet().parameters())
    print(f"parameters: {count} (published {PUBLISHED_PARAMETERS})")
    assert abs(count - PUBLISHED_PARAMETERS) / PUBLISHED_PARAMETERS < 0.01


def test_train_mode_backpropagates_to_every_parameter():
    model = AACVPMVSNet().train()
    out = model(*_inputs(b=2), levels=1)
    sum(d.mean() for d in out["depths"]).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert missing == []


def test_eval_is_deterministic_and_in_range():
    model = AACVPMVSNet().eval()
    with torch.inference_mode():
        a = model(*_inputs(), levels=1)
        b = model(*_inputs(), levels=1)
    assert torch.equal(a["depths"][0], b["depths"][0])
    assert torch.isfinite(a["depths"][0]).all() and (a["depths"][0] > 0).all()
    conf = a["confidence"]
    assert conf.min() >= 0 and conf.max() <= 1


def test_odd_image_sizes_give_outputs_of_the_input_size():
    model = AACVPMVSNet().eval()
    images, K, poses, lo, hi = _inputs(v=2, h=161, w=243)
    with torch.inference_mode():
        out = model(images, K, poses, lo, hi, levels=4)
    assert out["depths"][0].shape == (1, 161, 243)
    assert out["confidence"].shape == (1, 161, 243)
    assert out["depths"][4].shape == (1, 11, 16)


def test_heads_change_the_computation():
    torch.manual_seed(1)
    one = AACVPMVSNet(NetworkConfig(heads=1)).eval()
    two = AACVPMVSNet(NetworkConfig(heads=2)).eval()
    two.load_state_dict(one.state_dict())
    x = torch.rand(1, 3, 32, 32)
    with torch.inference_mode():
        assert not torch.allclose(one.features(x), two.features(x))


def test_checkpoint_round_trip_and_config_mismatch(tmp_path):
    import pytest

    from aacvp_cli.errors import InputError

    model = AACVPMVSNet(NetworkConfig(groups=8))
    save_checkpoint(tmp_path / "w.pt", model)
    loaded = load_model(tmp_path / "w.pt")
    assert loaded.config.groups == 8
    for key, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key])
    foreign = {"model": {f"module.{k}": v for k, v in AACVPMVSNet().state_dict().items()}}
    torch.save(foreign, tmp_path / "foreign.ckpt")
    assert load_model(tmp_path / "foreign.ckpt", NetworkConfig()).config.groups == 4
    with pytest.raises(InputError, match="shape"):
        load_model(tmp_path / "foreign.ckpt", NetworkConfig(groups=8))


def test_mode_expectation_stays_on_the_more_probable_of_two_surfaces():
    """A softmax split 0.6 / 0.4 between planes 2 and 9: the plain expectation lands between
    the two surfaces, the readout around the mode on the nearer one's neighbourhood."""
    from aacvp_cli.network.model import mode_expectation

    hyp = torch.arange(1.0, 13.0)[None, :, None, None].expand(1, 12, 2, 3)
    prob = torch.zeros(1, 12, 2, 3)
    prob[:, 1], prob[:, 2], prob[:, 3], prob[:, 9] = 0.1, 0.4, 0.1, 0.4
    plain = (prob * hyp).sum(1)
    torch.testing.assert_close(plain, torch.full((1, 2, 3), 0.1 * 2 + 0.4 * 3 + 0.1 * 4 + 0.4 * 10))
    around = mode_expectation(prob, hyp, 2)
    torch.testing.assert_close(around, torch.full((1, 2, 3), (0.1 * 2 + 0.4 * 3 + 0.1 * 4) / 0.6))
    torch.testing.assert_close(mode_expectation(prob, hyp, 0), torch.full((1, 2, 3), 3.0))
    torch.testing.assert_close(mode_expectation(prob, hyp, 11), plain)


def test_plane_motion_gives_the_whole_batch_the_planes_of_its_widest_baseline():
    # baseline 0.1 at depth 1-3, f = 60 at 80x64, coarse level 1/2: 30 * 0.1 * (2/3) / 47
    # = 0.043 pixels per plane with 48 planes; twice that in the second sample
    from aacvp_cli.config import DepthConfig

    images, K, poses, lo, hi = _inputs(b=2)
    poses[1, 1:, 0, 3] *= 2
    model = AACVPMVSNet().eval()
    with torch.inference_mode():
        plain = model(images, K, poses, lo, hi, levels=1)
        finer = model(images, K, poses, lo, hi, levels=1,
                      depth_config=DepthConfig(plane_motion=0.02))
        alone = model(images[:1], K[:1], poses[:1], lo[:1], hi[:1], levels=1,
                      depth_config=DepthConfig(plane_motion=0.02))
    assert plain["hypotheses"][-1].shape[1] == 48
    # 1 + 47 * 0.085 / 0.02 = 201 -> capped at 192; the first sample alone: 1 + 47 * 2.13 -> 104
    assert finer["hypotheses"][-1].shape[1] == 192
    assert alone["hypotheses"][-1].shape[1] == 104
