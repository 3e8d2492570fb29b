"""The int8 encoder on ONNX Runtime: the graph is the network, int8 agrees with fp32, rows are batch-invariant."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from rbpose.aae.model import PROFILES, Encoder, EncoderNet
from rbpose.aae.onnx_int8 import Int8Encoder, conv_graph, quantise
from rbpose.aae.precision import AGREEMENT_MIN, smooth_crops


@pytest.fixture(scope="module")
def net() -> EncoderNet:
    torch.manual_seed(0)
    return EncoderNet(PROFILES["fast"]).requires_grad_(False)


def test_the_graph_computes_the_torch_network(net):
    crops = smooth_crops(64, 12, seed=3).numpy()
    session = ort.InferenceSession(conv_graph(net), providers=["CPUExecutionProvider"])
    codes, features = session.run(["codes", "features"], {"crops": crops})
    ref = Encoder(net, torch.device("cpu"), torch.float32)
    np.testing.assert_allclose(features, ref.features(crops).numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(codes, ref.encode(crops).numpy(), atol=1e-5)


def test_int8_agrees_with_fp32_and_each_row_is_independent_of_its_batch(net):
    calibration, crops = smooth_crops(64, 48, seed=1).numpy(), smooth_crops(64, 30, seed=2).numpy()
    enc = Int8Encoder(net, quantise(net, calibration))
    z = enc.encode(crops)
    ref = Encoder(net, torch.device("cpu"), torch.float32).encode(crops)
    assert z.shape == (30, 128) and z.dtype == torch.float32 and enc.precision == "int8"
    assert torch.allclose(z.norm(dim=1), torch.ones(30), atol=1e-5)
    assert float((z * ref).sum(1).median()) >= AGREEMENT_MIN
    ones = torch.cat([enc.encode(crops[i:i + 1]) for i in range(30)])
    sevens = torch.cat([enc.encode(crops[i:i + 7]) for i in range(0, 30, 7)])
    assert torch.equal(z, ones) and torch.equal(z, sevens)  # bit for bit: what Int8Encoder.batch_invariant claims
    assert enc.encode(np.zeros((0, 64, 64, 3), np.uint8)).shape == (0, 128)
    assert enc.features(crops[:2]).shape == (2, 128 * 4 * 4)


def test_bad_crops_are_refused_as_by_the_torch_encoder(net):
    enc = Int8Encoder(net, quantise(net, smooth_crops(64, 16).numpy()))
    with pytest.raises(ValueError, match="uint8"):
        enc.encode(np.zeros((1, 64, 64, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(B, 64, 64, 3\)"):
        enc.encode(np.zeros((1, 32, 32, 3), np.uint8))
