"""Weight averaging of checkpoints: the mean of the parameters, one network only."""

import pytest
import torch

from aacvp_cli.config import NetworkConfig
from aacvp_cli.errors import InputError
from aacvp_cli.network.checkpoint import load_model, save_checkpoint
from aacvp_cli.network.model import AACVPMVSNet
from aacvp_cli.training.average import average_checkpoints, main


def _saved(path, config: NetworkConfig, seed: int, extra: dict | None = None):
    torch.manual_seed(seed)
    model = AACVPMVSNet(config)
    for name, buffer in model.named_buffers():  # distinct BatchNorm statistics per file
        if buffer.is_floating_point():
            buffer.uniform_(0.5, 1.5)
        elif name.endswith("num_batches_tracked"):
            buffer.fill_(seed)
    save_checkpoint(path, model, extra)
    return model.state_dict()


def test_the_average_is_the_weighted_mean_of_every_tensor(tmp_path):
    config = NetworkConfig()
    a = _saved(tmp_path / "a.pt", config, 1)
    b = _saved(tmp_path / "b.pt", config, 2)
    record = average_checkpoints([tmp_path / "a.pt", tmp_path / "b.pt"], tmp_path / "m.pt",
                                 [3.0, 1.0])
    assert record["average_weights"] == [0.75, 0.25]
    mean = load_model(tmp_path / "m.pt").state_dict()
    for key, value in a.items():
        if value.is_floating_point():
            torch.testing.assert_close(mean[key], 0.75 * value + 0.25 * b[key], msg=key)
        else:  # the step counters take the larger
            assert torch.equal(mean[key], torch.maximum(value, b[key])), key
    assert not torch.equal(mean["features.convs.0.weight"], a["features.convs.0.weight"])


def test_the_average_records_its_inputs_and_the_longest_history(tmp_path):
    from aacvp_cli.network.checkpoint import file_sha256, read_checkpoint

    _saved(tmp_path / "a.pt", NetworkConfig(), 1, {"iteration": 175, "init_iterations": 8992})
    _saved(tmp_path / "b.pt", NetworkConfig(), 2)  # a file without history (a soup, say)
    average_checkpoints([tmp_path / "a.pt", tmp_path / "b.pt"], tmp_path / "m.pt")
    payload = read_checkpoint(tmp_path / "m.pt")
    assert payload["init_iterations"] == 175 + 8992
    assert payload["averaged_sha256"] == [file_sha256(tmp_path / "a.pt"),
                                          file_sha256(tmp_path / "b.pt")]


def test_a_file_averaged_with_itself_is_unchanged(tmp_path):
    a = _saved(tmp_path / "a.pt", NetworkConfig(), 1)
    main([str(tmp_path / "m.pt"), str(tmp_path / "a.pt"), str(tmp_path / "a.pt")])
    for key, value in load_model(tmp_path / "m.pt").state_dict().items():
        torch.testing.assert_close(value, a[key], rtol=0, atol=1e-7, msg=key)


def test_a_plain_mean_file_joins_a_source_weights_run_with_zero_weighting(tmp_path):
    plain = _saved(tmp_path / "plain.pt", NetworkConfig(), 1)
    weighted = _saved(tmp_path / "sw.pt", NetworkConfig(source_weights=True), 2)
    average_checkpoints([tmp_path / "plain.pt", tmp_path / "sw.pt"], tmp_path / "m.pt")
    model = load_model(tmp_path / "m.pt")
    assert model.config.source_weights
    state = model.state_dict()
    last = [k for k in weighted if k.startswith("source_weighting.") and "net.2" in k]
    assert last, "the weighting's last layer is named source_weighting.net.2"
    for key in last:  # the plain file's weighting is the zero last layer: half of the run's
        torch.testing.assert_close(state[key], 0.5 * weighted[key], msg=key)
    key = "features.convs.0.weight"
    torch.testing.assert_close(state[key], 0.5 * (plain[key] + weighted[key]))


def test_different_networks_or_bad_weights_are_refused(tmp_path):
    _saved(tmp_path / "a.pt", NetworkConfig(), 1)
    _saved(tmp_path / "g8.pt", NetworkConfig(groups=8), 2)
    with pytest.raises(InputError, match="another network"):
        average_checkpoints([tmp_path / "a.pt", tmp_path / "g8.pt"], tmp_path / "m.pt")
    with pytest.raises(InputError, match="one non-negative weight"):
        average_checkpoints([tmp_path / "a.pt", tmp_path / "a.pt"], tmp_path / "m.pt", [1.0])
    with pytest.raises(InputError, match="at least two"):
        average_checkpoints([tmp_path / "a.pt"], tmp_path / "m.pt")
    assert not (tmp_path / "m.pt").exists()


def test_the_command_line_ends_a_user_error_with_one_sentence_and_exit_2(tmp_path, capsys):
    _saved(tmp_path / "a.pt", NetworkConfig(), 1)
    with pytest.raises(SystemExit) as stop:
        main([str(tmp_path / "m.pt"), str(tmp_path / "a.pt")])
    assert stop.value.code == 2
    assert capsys.readouterr().err.strip() == "error: Give at least two checkpoints to average."
