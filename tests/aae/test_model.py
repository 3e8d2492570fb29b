"""Network, device choice, inference encoder and the bootstrapped loss, on tensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rbpose.aae.loss import bootstrapped_l2
from rbpose.aae.model import PROFILES, AutoEncoder, Encoder, EncoderNet, get_profile, select_device


@pytest.mark.parametrize("name", ["fast", "full"])
def test_autoencoder_shapes(name):
    p = get_profile(name)
    m = AutoEncoder(p)
    x = torch.rand(2, 3, p.input_size, p.input_size)
    with torch.no_grad():
        out, z = m(x)
    assert out.shape == x.shape and z.shape == (2, p.code_dim)
    assert float(out.min()) >= 0 and float(out.max()) <= 1  # sigmoid output


def test_unknown_profile_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown model profile"):
        get_profile("huge")


def test_select_device_returns_device_dtype_reason():
    device, dtype, reason = select_device()
    assert isinstance(device, torch.device) and dtype in (torch.float32, torch.bfloat16, torch.float16)
    assert reason.startswith(device.type)
    if device.type == "cpu":
        amx = hasattr(torch.cpu, "_is_amx_tile_supported") and torch.cpu._is_amx_tile_supported()
        assert dtype == (torch.bfloat16 if amx else torch.float32)


def test_encoder_codes_are_unit_and_precision_independent():
    torch.manual_seed(0)
    net = EncoderNet(PROFILES["fast"])
    crops = np.random.default_rng(0).integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
    z32 = Encoder(net, torch.device("cpu"), torch.float32).encode(crops)
    zbf = Encoder(EncoderNet(PROFILES["fast"]).requires_grad_(False), torch.device("cpu"), torch.float32)
    zbf.net.load_state_dict(net.state_dict())
    zbf = Encoder(zbf.net, torch.device("cpu"), torch.bfloat16).encode(torch.from_numpy(crops))
    assert z32.shape == (5, 128) and z32.dtype == torch.float32
    assert torch.allclose(z32.norm(dim=1), torch.ones(5), atol=1e-5)
    cos = (z32 * zbf).sum(1)
    assert float(cos.min()) > 0.995, cos


def test_encoder_rejects_bad_crops():
    enc = Encoder(EncoderNet(PROFILES["fast"]), torch.device("cpu"), torch.float32)
    with pytest.raises(ValueError, match="uint8"):
        enc.encode(np.zeros((1, 64, 64, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(B, 64, 64, 3\)"):
        enc.encode(np.zeros((1, 32, 32, 3), np.uint8))
    assert enc.encode(np.zeros((0, 64, 64, 3), np.uint8)).shape == (0, 128)


def test_bootstrapped_l2_keeps_the_worst_quarter():
    target = torch.zeros(1, 3, 4, 4)
    out = torch.zeros(1, 3, 4, 4)
    out[0, :, 0, :] = 1.0  # 4 of 16 pixels wrong by 1 in each of 3 channels: error 3 per pixel
    assert float(bootstrapped_l2(out, target, 0.25)) == pytest.approx(3.0)
    assert float(bootstrapped_l2(out, target, 1.0)) == pytest.approx(0.75)
    with pytest.raises(ValueError):
        bootstrapped_l2(out, target[:, :2])
