"""The stereo depth sensor model (rbpose.scene.depth_sensor) on synthetic depth images."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.scene.depth_sensor import StereoDepthModel


def test_noise_grows_with_the_square_of_depth_and_readings_come_in_millimetres():
    m = StereoDepthModel(dropout=0.0, edge_band_px=0)
    rng = np.random.default_rng(0)
    sd = {}
    for z in (0.8, 1.6):
        out = m.apply(np.full((200, 200), z, np.float32), None, rng)
        assert np.allclose(out / 0.001, np.round(out / 0.001), atol=1e-3)
        sd[z] = float(out.std())
    expected = 0.8 ** 2 * m.disparity_sigma_px / (m.focal_px * m.baseline_m)
    assert sd[0.8] == pytest.approx(expected, rel=0.15)
    assert sd[1.6] / sd[0.8] == pytest.approx(4.0, rel=0.2)


def test_holes_beside_depth_steps_on_dark_surfaces_and_where_there_was_nothing():
    z = np.full((60, 80), 2.0, np.float32)
    z[20:40, 30:50] = 0.8  # an object in front of a wall
    z[0:5, 0:5] = 0.0  # no reading in the clean image either
    rgb = np.full((60, 80, 3), 128, np.uint8)
    rgb[50:, :] = 5  # a dark strip along the bottom
    m = StereoDepthModel(dropout=0.0, dark_dropout=1.0)
    out = m.apply(z, rgb, np.random.default_rng(1))
    assert (out[0:5, 0:5] == 0).all()
    assert (out[20:40, 28:30] == 0).all() and (out[20:40, 50:52] == 0).all()  # the wall beside the object
    assert (out[22:38, 32:48] > 0).all()  # the object itself
    assert (out[50:, :] == 0).all() and (out[10:15, 60:] > 0).all()


def test_the_same_seed_gives_the_same_reading_and_bad_input_is_refused():
    z = np.full((30, 30), 1.0, np.float32)
    m = StereoDepthModel()
    a = m.apply(z, None, np.random.default_rng((3, 7)))
    b = m.apply(z, None, np.random.default_rng((3, 7)))
    assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="depth must be"):
        m.apply(np.ones((3, 3, 1)), None, np.random.default_rng(0))
