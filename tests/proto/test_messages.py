"""Round trips of every message kind and each invalid case the validator must refuse."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from rbpose.proto import ALL_MESSAGES, Frame, PoseEstimate, ProtocolError, ScoreReply, ScoreRequest, TrackCommand
from rbpose.proto.codec import array_to_wire
from tests.proto.factories import K, examples, frame


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if dataclasses.is_dataclass(a):
        return all(_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("name", sorted(examples()))
def test_round_trip(name):
    msg = examples()[name]
    back = type(msg).decode(msg.encode())
    assert _equal(msg, back), name


def test_every_kind_has_an_example():
    kinds = {type(m) for m in examples().values()}
    assert kinds == set(ALL_MESSAGES)


def test_frame_pixels_and_jpeg():
    f = frame()
    assert np.array_equal(Frame.decode(f.encode()).rgb(), f.rgb())
    j = examples()["frame_jpeg"]
    img = Frame.decode(j.encode()).rgb()
    assert img.shape == (16, 16, 3) and abs(int(img.mean()) - 90) <= 2


def _wire(msg) -> dict:
    d = msg.to_wire()
    d["k"], d["v"] = msg.KIND, 1
    return d


def _refused(cls, d: dict, field: str) -> ProtocolError:
    with pytest.raises(ProtocolError) as ei:
        cls.decode(msgpack.packb(d, use_bin_type=True))
    assert ei.value.field.startswith(field), (ei.value.field, str(ei.value))
    return ei.value


def test_truncated_and_random_bytes():
    data = frame().encode()
    for n in (0, 1, 10, len(data) // 2, len(data) - 1):
        with pytest.raises(ProtocolError):
            Frame.decode(data[:n])
    with pytest.raises(ProtocolError):
        Frame.decode(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())


def test_oversize_refused_before_decoding():
    big = b"\x00" * (TrackCommand.MAX_BYTES + 1)
    err = pytest.raises(ProtocolError, TrackCommand.decode, big).value
    assert "cap" in str(err)


def test_wrong_kind_and_version():
    d = _wire(examples()["track_command"])
    d["k"] = "frame"
    _refused(TrackCommand, d, "k")
    d = _wire(examples()["track_command"])
    d["v"] = 2
    _refused(TrackCommand, d, "v")


def test_extension_types_refused():
    d = _wire(examples()["track_command_stop"])
    d["track"] = msgpack.ExtType(5, b"xx")
    with pytest.raises(ProtocolError):
        TrackCommand.decode(msgpack.packb(d, use_bin_type=True))


def test_rgb_size_mismatch():
    d = _wire(frame())
    d["data"] = d["data"][:-3]
    assert "h*w*c" in str(_refused(Frame, d, "data"))


def test_wrong_dtype_and_shape():
    d = _wire(examples()["score_request"])
    d["translations"] = array_to_wire(np.ones((10, 3)), "<f8")
    _refused(ScoreRequest, d, "translations")
    d["translations"] = array_to_wire(np.ones((10, 2)), "<f4")
    _refused(ScoreRequest, d, "translations")
    d["translations"] = {"dtype": "<f4", "shape": [10, 3], "data": b"\x00" * 12}
    _refused(ScoreRequest, d, "translations")
    d["translations"] = [[1.0, 2.0, 3.0]]  # nested lists are not arrays
    _refused(ScoreRequest, d, "translations")


def test_particle_count_above_maximum():
    d = _wire(examples()["score_request"])
    d["translations"] = array_to_wire(np.ones((5000, 3)), "<f4")
    assert "maximum" in str(_refused(ScoreRequest, d, "translations"))


def test_nan_and_infinity():
    d = _wire(examples()["score_request"])
    t = np.ones((4, 3), np.float32)
    t[1, 0] = np.nan
    d["translations"] = array_to_wire(t, "<f4")
    assert "NaN" in str(_refused(ScoreRequest, d, "translations"))
    d = _wire(examples()["pose_estimate"])
    d["confidence"] = float("inf")
    _refused(PoseEstimate, d, "confidence")
    d = _wire(examples()["score_reply"])
    s = np.ones((100, 50), np.float16)
    s[0, 0] = np.inf
    d["support_sims"] = array_to_wire(s, "<f2")
    _refused(ScoreReply, d, "support_sims")


def test_non_unit_quaternion():
    d = _wire(examples()["pose_estimate"])
    d["quaternion_wxyz"] = array_to_wire(np.array([1.0, 0.1, 0.0, 0.0]), "<f8")
    assert "unit quaternion" in str(_refused(PoseEstimate, d, "quaternion_wxyz"))


def test_box_outside_image():
    d = _wire(examples()["track_command"])
    d["bbox"] = array_to_wire(np.array([600.0, 20.0, 100.0, 100.0]), "<f8")
    assert "outside" in str(_refused(TrackCommand, d, "bbox"))
    d["bbox"] = array_to_wire(np.array([10.0, 20.0, -5.0, 100.0]), "<f8")
    _refused(TrackCommand, d, "bbox")


def test_unknown_enum_values():
    d = _wire(examples()["track_command"])
    d["action"] = "explode"
    _refused(TrackCommand, d, "action")
    d = _wire(examples()["pose_estimate"])
    d["status"] = "great"
    _refused(PoseEstimate, d, "status")
    d = _wire(frame())
    d["encoding"] = "bgr8"
    _refused(Frame, d, "encoding")


def test_bad_identifiers_and_missing_fields():
    d = _wire(examples()["track_command"])
    d["track"] = "a/b"
    _refused(TrackCommand, d, "track")
    d = _wire(examples()["track_command"])
    del d["object"]
    _refused(TrackCommand, d, "object")
    d = _wire(frame())
    d["K"] = array_to_wire(np.zeros((3, 3)), "<f8")
    _refused(Frame, d, "K")


def test_encoder_refuses_oversize_message():
    huge = Frame("cam0", 0, 0, K, 4096, 4096, "rgb8", b"\x00" * (4096 * 4096 * 3), np.zeros((4096, 4096), np.float32))
    with pytest.raises(ProtocolError):
        huge.encode()


def test_pose_matrix_agrees_with_the_geometry_module():
    from rbpose.common.geometry import matrix_to_quaternion, pose_matrix, quaternion_to_matrix, random_rotations

    rng = np.random.default_rng(3)
    for R in random_rotations(20, rng):
        q, t = matrix_to_quaternion(R), rng.normal(size=3)
        est = dataclasses.replace(examples()["pose_estimate"], quaternion_wxyz=q, translation_m=t)
        assert np.allclose(est.matrix(), pose_matrix(quaternion_to_matrix(q), t), atol=1e-12)


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return a == b


@pytest.mark.parametrize("name", sorted(examples()))
def test_messages_encoded_by_the_first_codec_still_decode(name):
    """tests/proto/wire_v1/ holds every example message as encoded by the hand-written codec that preceded the
    declared schemas (wire version 1): the declarations must read them back unchanged."""
    from pathlib import Path

    expected = examples()[name]
    old = (Path(__file__).parent / "wire_v1" / f"{name}.msgpack").read_bytes()
    got = type(expected).decode(old)
    assert _same(got, expected), name
    assert _same(type(expected).decode(got.encode()), expected)
    assert msgpack.unpackb(got.encode(), raw=False).keys() == msgpack.unpackb(old, raw=False).keys()


def _tracking_sims(n: int = 100, s: int = 2100, seed: int = 0) -> np.ndarray:
    """(n, s) float16 similarities shaped like a tracking reply: most far below the best, a few near it."""
    rng = np.random.default_rng(seed)
    sims = rng.uniform(0.2, 0.8, (n, s))
    near = rng.random((n, s)) < 0.01
    sims[near] = rng.uniform(0.85, 0.97, near.sum())
    return sims.astype(np.float16)


def _sparse_reply(sims: np.ndarray, keep_within: float = 0.15) -> ScoreReply:
    from rbpose.proto import compact_support

    n = sims.shape[0]
    best = sims.max(axis=1).astype(np.float32)
    fields = compact_support(sims, float(best.max()), keep_within)
    assert fields is not None
    return ScoreReply(7, "t", 3, ok=True, **fields, top_idx=np.zeros((n, 8), np.int32),
                      top_sims=np.sort(sims, axis=1)[:, ::-1][:, :8].copy(), best=best)


def test_a_sparse_reply_keeps_what_is_within_reach_and_each_rows_best():
    from rbpose.proto.messages import DROPPED_SIMILARITY, KEPT_PER_ROW

    sims = _tracking_sims()
    sparse = _sparse_reply(sims)
    dense = dataclasses.replace(sparse, support_size=None, kept_counts=None, kept_cols=None, kept_sims=None,
                                support_sims=sims)
    payload = sparse.encode()
    assert len(payload) * 10 < len(dense.encode())  # ~1 % of the entries within reach
    back = ScoreReply.decode(payload)
    assert back.support_sims.shape == sims.shape and back.kept_cols is None
    within = sims >= np.float16((1 - 0.15) * float(sims.max()))
    assert np.array_equal(back.support_sims[within], sims[within])
    kept = back.support_sims != np.float16(DROPPED_SIMILARITY)
    assert (kept.sum(axis=1) >= KEPT_PER_ROW).all()
    order = np.sort(sims, axis=1)
    assert np.array_equal(np.sort(back.support_sims, axis=1)[:, -KEPT_PER_ROW:], order[:, -KEPT_PER_ROW:])
    assert (back.support_sims[~kept] == np.float16(DROPPED_SIMILARITY)).all() and kept.sum() < within.sum() + 500
    # A decoded sparse reply is an ordinary dense one: encoding it again gives the dense form.
    assert ScoreReply.decode(back.encode()).support_sims.shape == sims.shape


def test_compact_support_gives_up_when_it_would_not_be_smaller():
    from rbpose.proto import compact_support

    sims = np.full((10, 300), 0.95, np.float16)
    assert compact_support(sims, 0.95, 0.15) is None


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda d: d.pop("kept_cols"), "kept_cols"),
        (lambda d: d.update(support_sims=array_to_wire(np.zeros((100, 2100)), "<f2")), "support_sims"),
        (lambda d: d.update(kept_counts=array_to_wire(np.ones(100), "<u2")), "kept_counts"),
        (lambda d: d.update(kept_counts=array_to_wire(np.ones(99), "<u2")), "kept_counts"),
        (lambda d: d.update(support_size=5), "kept_cols"),
        (lambda d: d.update(kept_sims=array_to_wire(np.full(d["kept_cols"]["shape"][0], 1.5), "<f2")), "support_sims"),
    ],
    ids=["piece-missing", "both-forms", "counts-wrong-sum", "counts-wrong-length", "column-outside",
         "similarity-above-1"],
)
def test_broken_sparse_replies_are_refused_naming_the_field(change, field):
    d = _wire(_sparse_reply(_tracking_sims()))
    change(d)
    _refused(ScoreReply, d, field)


def test_a_sparse_reply_may_not_describe_more_than_a_dense_one_could_carry():
    """600 particles x 65,536 columns (78 MB dense) from a few bytes: refused before anything is allocated."""
    d = _wire(_sparse_reply(_tracking_sims(n=600, s=300)))
    d.update(support_size=65536)
    assert "exceed" in str(_refused(ScoreReply, d, "support_size"))


@pytest.mark.parametrize(
    ("depth", "dtype", "why"),
    [(np.full((4, 5), np.nan), "<f4", "NaN"), (np.full((4, 5), -0.5), "<f4", "negative"),
     (np.ones((5, 4)), "<f4", "dimension"), (np.ones((4, 5, 1)), "<f4", "dimensions"),
     (np.ones((4, 5)), "<f8", "dtype")],
    ids=["nan", "negative", "wrong-shape", "wrong-rank", "wrong-dtype"],
)
def test_bad_depth_is_refused_naming_the_field(depth, dtype, why):
    d = _wire(examples()["frame_depth"])
    d["depth"] = array_to_wire(depth, dtype)
    err = _refused(Frame, d, "depth")
    assert why in str(err), str(err)


def test_depth_scores_are_checked_and_absent_without_depth():
    """A reply for a frame without depth has no depth_scores on the wire (revision-4 field left out)."""
    plain = examples()["score_reply"]
    assert b"depth_scores" not in plain.encode() and ScoreReply.decode(plain.encode()).depth_scores is None
    with_depth = dataclasses.replace(plain, support_sims=plain.support_sims[:4], top_idx=plain.top_idx[:4],
                                     top_sims=plain.top_sims[:4], best=plain.best[:4],
                                     depth_scores=np.array([0.9, 0.0, -1.0, 1.0], np.float32))
    assert np.array_equal(ScoreReply.decode(with_depth.encode()).depth_scores, with_depth.depth_scores)
    for bad, why in ((np.array([0.5, 0.5, 0.5], np.float32), "dimension"), (np.array([0.5, 1.5, 0, 0]), "outside"),
                     (np.array([0.5, -0.5, 0, 0]), "outside")):
        d = _wire(with_depth)
        d["depth_scores"] = array_to_wire(bad, "<f4")
        assert why in str(_refused(ScoreReply, d, "depth_scores"))


def test_scored_translations_travel_only_when_moved_onto_the_surface_and_are_checked():
    """A request asks for its translations on the observed surface (revision 5); the reply then says where it
    scored them. Neither field is on the wire when unused; bad scored translations are refused naming the field."""
    req = examples()["score_request"]
    assert b"on_surface" not in req.encode() and not ScoreRequest.decode(req.encode()).on_surface
    assert ScoreRequest.decode(dataclasses.replace(req, on_surface=True).encode()).on_surface
    plain = examples()["score_reply"]
    assert b"translations" not in plain.encode() and ScoreReply.decode(plain.encode()).translations is None
    n = plain.best.shape[0]
    t = np.tile(np.array([0.01, -0.02, 0.8], np.float32), (n, 1))
    moved = dataclasses.replace(plain, translations=t)
    assert np.array_equal(ScoreReply.decode(moved.encode()).translations, t)
    for bad, why in ((t[:-1], "dimension"), (t * np.array([1, 1, -1], np.float32), "positive"),
                     (np.full_like(t, np.nan), "NaN")):
        d = _wire(moved)
        d["translations"] = array_to_wire(bad, "<f4")
        assert why in str(_refused(ScoreReply, d, "translations"))
