"""The MCAP recording format (rbpose.scene.recording) on its own: keys to topics, the JSON form of wire maps
(exact), decoding by schema name, and clear errors for files that are not recordings or hold several cameras."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.writer import Writer

from rbpose.proto import Frame, PoseEstimate, ProtocolError, keys
from rbpose.proto.codec import unpack
from rbpose.scene.recording import (
    McapRecording,
    McapSource,
    RecordingError,
    decode_message,
    json_schema,
    json_to_wire,
    kind_of_key,
    message_encoding,
    topic_of_key,
    wire_to_json,
)
from rbpose.scene.sources import open_source

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def test_keys_topics_and_encodings():
    assert kind_of_key(keys.frame("c1")) == "frame" and topic_of_key(keys.frame("c1")) == "/cam/c1/frame"
    assert kind_of_key(keys.pose("t")) == "pose_estimate" and topic_of_key(keys.track_command("t")) == "/track/t/cmd"
    assert topic_of_key(keys.worker_status("g")) == "/gpu/g/status"
    for bad in (keys.score("g"), keys.filter_tracks("f"), "other/@v1/cam/c/frame", keys.PREFIX + "/cam/c/pose"):
        with pytest.raises(ValueError, match="not a recordable"):
            kind_of_key(bad)
    assert message_encoding("frame") == "msgpack" and message_encoding("pose_estimate") == "json"
    with pytest.raises(ValueError, match="unknown message kind"):
        json_schema("score_reply")


def test_json_form_is_exact_and_decodes_through_the_project_decoder():
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    p = PoseEstimate("t", "obj", "c", 3, 10, q / np.linalg.norm(q), rng.normal(size=3), np.diag(rng.uniform(size=6)),
                     0.123456789, "stale", latency_ms={"total": 1 / 3}, modes=rng.normal(size=(2, 4)))
    wire = p.encode()
    obj = wire_to_json(unpack(wire, p.KIND, p.MAX_BYTES))
    text = json.dumps(obj)
    assert json.loads(text)["translation_m"]["data"] == [float(v) for v in p.translation_m]
    back = decode_message("rbpose.pose_estimate", "json", text.encode())
    assert back.encode() == wire  # bit-exact, float64 through JSON
    f32 = np.array([1 / 3, np.pi, 1e-30], np.float32)
    arr = {"dtype": "<f4", "shape": [3], "data": f32.tobytes()}
    assert json_to_wire(json.loads(json.dumps(wire_to_json(arr)))) == arr  # float32 too
    with pytest.raises(RecordingError, match="unknown schema"):
        decode_message("other.thing", "json", b"{}")
    with pytest.raises(RecordingError, match="encoding"):
        decode_message("rbpose.pose_estimate", "cbor", wire)
    with pytest.raises(ProtocolError):
        decode_message("rbpose.pose_estimate", "json", b"[1, 2]")
    with pytest.raises(ProtocolError):
        decode_message("rbpose.pose_estimate", "json", b"{not json")


def _write(path, frames_by_camera: dict[str, int]) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("rbpose.frame", "jsonschema", json.dumps(json_schema("frame")).encode())
        for cam, n in frames_by_camera.items():
            cid = w.register_channel(f"/cam/{cam}/frame", "msgpack", sid)
            for i in range(n):
                fr = Frame.from_rgb(cam, i, 100 + i, K, np.full((4, 6, 3), i, np.uint8))
                w.add_message(cid, 100 + i, fr.encode(), 100 + i)
        w.finish()


def test_files_that_are_not_recordings_are_refused_clearly(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        McapRecording(tmp_path / "none.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(RecordingError, match="not a readable MCAP"):
        McapRecording(junk)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.register_channel("/x", "json", w.register_schema("other.Thing", "jsonschema", b"{}"))
        w.finish()
    with pytest.raises(RecordingError, match="no rbpose channels"):
        McapRecording(other)


def test_a_camera_is_chosen_when_several_were_recorded(tmp_path):
    path = tmp_path / "two.mcap"
    _write(path, {"a": 2, "b": 3})
    with pytest.raises(RecordingError, match="choose one"):
        McapSource(path)
    with pytest.raises(RecordingError, match="no frames of camera 'c'"):
        McapSource(path, camera="c")
    with open_source(f"mcap:{path}", camera="b") as src:
        frames = list(src)
    assert [f.frame_id for f in frames] == [0, 1, 2] and [int(f.rgb[0, 0, 0]) for f in frames] == [0, 1, 2]
    assert all(f.depth is None and f.gt == [] for f in frames)
