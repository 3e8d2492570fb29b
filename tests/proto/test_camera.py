"""The camera model (rbpose.proto.camera): one rule for a camera matrix, used by the wire decoder."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from rbpose.proto import Frame, FrameInfo, Intrinsics, ProtocolError, check_K
from rbpose.proto.codec import array_to_wire
from tests.proto.factories import K, frame

# (bad K, the words its error must contain): every one is refused by Intrinsics.from_K and by the decoder.
BAD_K = [
    (np.eye(4), r"\(3, 3\)"),
    (np.diag([np.nan, 600.0, 1.0]), "NaN"),
    (np.diag([600.0, np.inf, 1.0]), "NaN"),
    (np.diag([0.0, 600.0, 1.0]), "positive focal"),
    (np.diag([600.0, -600.0, 1.0]), "positive focal"),
    (np.array([[600.0, 2.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]), "skew"),  # skewed
    (np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 2.0]]), "last row"),  # scaled K
    (np.array([[600.0, 0.0, 320.0], [1.0, 600.0, 240.0], [0.0, 0.0, 1.0]]), "pinhole"),
    (np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [1e-3, 0.0, 1.0]]), "pinhole"),
]


def test_intrinsics_round_trip_a_camera_matrix():
    cam = Intrinsics.from_K(np.array([[612.5, 0, 318.25], [0, 608.0, 242.5], [0, 0, 1]]), 640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.size) == (612.5, 608.0, 318.25, 242.5, (640, 480))
    assert cam.f_mean == pytest.approx(610.25)
    np.testing.assert_array_equal(cam.K, [[612.5, 0, 318.25], [0, 608.0, 242.5], [0, 0, 1]])
    np.testing.assert_allclose(cam.K_inv @ cam.K, np.eye(3), atol=1e-15)
    np.testing.assert_array_equal(np.asarray(cam), cam.K)  # usable wherever a K array is
    assert Intrinsics.from_K(cam) is cam and Intrinsics.from_K(cam.K.tolist()) == cam.with_size(None, None)
    # float noise within the tolerance on the fixed entries is cleaned up to exact zeros and one
    noisy = cam.K + np.array([[0, 1e-12, 0], [-1e-12, 0, 0], [0, 1e-13, 1e-12]])
    np.testing.assert_array_equal(check_K(noisy), cam.K)


@pytest.mark.parametrize(("bad", "words"), BAD_K)
def test_the_one_rule_refuses_what_rbpose_cannot_model(bad, words):
    with pytest.raises(ValueError, match=words):
        Intrinsics.from_K(bad)
    with pytest.raises(ValueError):
        Intrinsics(600.0, 600.0, 320.0, 240.0, width=0)


@pytest.mark.parametrize(("bad", "words"), BAD_K[1:])
def test_the_wire_decoder_refuses_the_same_matrices(bad, words):
    """A frame (or frame notice) whose K breaks the rule is refused with the rule's own message; before, the
    decoder let a skewed K through (nothing downstream models skew) while the renderer refused it."""
    for msg in (frame(), FrameInfo("cam0", 7, 123, K, 640, 480, 99)):
        d = msgpack.unpackb(msg.encode(), raw=False)
        d["K"] = array_to_wire(bad, "<f8")
        with pytest.raises(ProtocolError, match=words) as err:
            type(msg).decode(msgpack.packb(d, use_bin_type=True))
        assert err.value.field == "K"


def test_wire_format_is_unchanged_and_frames_know_their_camera():
    f = Frame.decode(frame().encode())
    d = msgpack.unpackb(frame().encode(), raw=False)
    assert d["K"]["dtype"] == "<f8" and d["K"]["shape"] == [3, 3]  # K stays a (3, 3) float64 array map
    assert isinstance(f.K, np.ndarray) and f.K.dtype == np.float64
    np.testing.assert_array_equal(f.K, K)
    assert f.intrinsics == Intrinsics(600.0, 600.0, 320.0, 240.0, f.width, f.height)
    assert f.info().intrinsics == f.intrinsics
