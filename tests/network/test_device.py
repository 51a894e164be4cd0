"""Same code on every device: tensors follow the inputs' device; CUDA when there is one."""

import pytest
import torch

from aacvp_cli.network.fast_inference import prepare_for_inference
from aacvp_cli.network.model import AACVPMVSNet
from tests.network.helpers import sideways_batch


def _inputs(device, h=32, w=48, v=3):
    return sideways_batch(h, w, focal=40.0, v=v, device=device)


def _devices(out) -> set:
    found = set()
    for value in out.values():
        for tensor in value if isinstance(value, list) else [value]:
            found.add(tensor.device.type)
    return found


@pytest.mark.parametrize("prepared", [False, True])
def test_every_tensor_follows_the_input_device(prepared):
    # The meta device has no data: any tensor made on the CPU by mistake (a missing
    # device=...) meets a meta tensor and raises, so this checks the device plumbing of the
    # code path a GPU would take, on a machine without one.
    model = AACVPMVSNet().eval()
    model = prepare_for_inference(model, "meta", "fp32") if prepared else model.to("meta")
    with torch.inference_mode():
        out = model(*_inputs("meta"), levels=1)
    assert _devices(out) == {"meta"}
    assert out["depths"][0].shape == (1, 32, 48)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_matches_the_cpu(precision):
    torch.manual_seed(0)
    model = AACVPMVSNet().eval()
    with torch.inference_mode():
        ref = model(*_inputs("cpu"), levels=1)
        gpu = prepare_for_inference(model, "cuda", precision)
        out = gpu(*_inputs("cuda"), levels=1)
    assert _devices(out) == {"cuda"}
    tol = 1e-3 if precision == "fp32" else 2e-2
    torch.testing.assert_close(out["depths"][0].cpu(), ref["depths"][0], rtol=tol, atol=tol)
