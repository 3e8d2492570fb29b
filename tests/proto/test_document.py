"""The protocol document is generated from the declarations and is current; a client written from it alone
(zenoh + msgpack + numpy, no rbpose) drives a real deployment."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from busutil import wait_until

from rbpose.proto import ALL_MESSAGES, keys
from rbpose.proto.document import json_schemas, protocol_markdown

REPO = Path(__file__).resolve().parents[2]


def test_the_committed_document_is_what_the_declarations_give():
    """docs/protocol.md and docs/schemas/ are generated (`rbpose protocol`); regenerate them after a change."""
    assert (REPO / "docs" / "protocol.md").read_text() == protocol_markdown(), "run `rbpose protocol`"
    for kind, schema in json_schemas().items():
        on_disk = json.loads((REPO / "docs" / "schemas" / f"{kind}.json").read_text())
        assert on_disk == json.loads(json.dumps(schema)), f"docs/schemas/{kind}.json: run `rbpose protocol`"


def test_every_kind_is_documented_with_its_key():
    doc = protocol_markdown()
    probes = {"camera": "c1", "worker": "w1", "track": "t1", "filter": "f1"}
    builders = {"frame": keys.frame("c1"), "frame_info": keys.frame_info("c1"), "ground_truth": keys.ground_truth("c1"),
                "score_request": keys.score("w1"), "score_reply": keys.score("w1"),
                "track_command": keys.track_command("t1"), "pose_estimate": keys.pose("t1"),
                "worker_status": keys.worker_status("w1"), "track_list": keys.filter_tracks("f1")}
    for cls in ALL_MESSAGES:
        assert f"### `{cls.KIND}`" in doc
        key = cls.KEY.split(" ")[0]
        for name, value in probes.items():
            key = key.replace(f"<{name}>", value)
        assert key == builders[cls.KIND], (cls.KIND, cls.KEY)


def test_json_schemas_accept_real_messages_and_refuse_broken_ones():
    jsonschema = pytest.importorskip("jsonschema")
    import msgpack
    from proto.factories import examples

    schemas = json_schemas()

    def as_json(obj):  # bin -> a string of that length, so the schema's structure can be checked
        if isinstance(obj, dict):
            return {k: as_json(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [as_json(v) for v in obj]
        return obj.hex() if isinstance(obj, bytes) else obj

    for msg in examples().values():
        doc = as_json(msgpack.unpackb(msg.encode(), raw=False))
        jsonschema.validate(doc, schemas[msg.KIND])
        broken = dict(doc, k="nonsense")
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(broken, schemas[msg.KIND])


RAW_CLIENT = textwrap.dedent('''
    """A client written from docs/protocol.md alone: zenoh, msgpack and numpy, nothing of rbpose."""
    import json, sys, time
    import msgpack, numpy as np, zenoh

    endpoint, frames_file, q, t = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.loads(sys.argv[4])
    P = "rbpose/@v1"

    def arr(a, dtype):
        a = np.ascontiguousarray(a, dtype=dtype)
        return {"dtype": np.dtype(dtype).str, "shape": list(a.shape), "data": a.tobytes()}

    def msg(kind, **fields):
        return msgpack.packb({"k": kind, "v": 1, **fields}, use_bin_type=True)

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    data = np.load(frames_file)
    rgb, K = data["rgb"], data["K"]
    poses = []
    with zenoh.open(conf) as s:
        def on_pose(sample):
            m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            assert m["k"] == "pose_estimate" and m["v"] == 1
            quat = np.frombuffer(m["quaternion_wxyz"]["data"], m["quaternion_wxyz"]["dtype"])
            trans = np.frombuffer(m["translation_m"]["data"], m["translation_m"]["dtype"])
            poses.append((m["frame_id"], m["status"], quat.tolist(), trans.tolist()))
        sub = s.declare_subscriber(P + "/track/raw1/pose", on_pose)
        cmd = s.declare_publisher(P + "/track/raw1/cmd")
        fpub = s.declare_publisher(P + "/cam/rawcam/frame")
        ipub = s.declare_publisher(P + "/cam/rawcam/info")
        time.sleep(1.0)  # let the subscriptions meet (declarations travel asynchronously)
        cmd.put(msg("track_command", action="start", track="raw1", object="006_mustard_bottle", camera="rawcam",
                    bbox=None, quaternion_wxyz=arr(q, "<f8"), translation_m=arr(t, "<f8"), image_size=None,
                    params=None, stamp_ns=time.time_ns(), seq=1))
        time.sleep(0.5)
        h, w = rgb.shape[1:3]
        for i in range(len(rgb)):
            common = dict(camera="rawcam", frame_id=i, stamp_ns=i * 33_333_333, K=arr(K, "<f8"), width=w, height=h,
                          publish_ns=time.time_ns())
            fpub.put(msg("frame", encoding="rgb8", data=rgb[i].tobytes(), depth=None, **common))
            ipub.put(msg("frame_info", **common))
            end = time.monotonic() + 20
            while not any(p[0] == i for p in poses) and time.monotonic() < end:
                time.sleep(0.01)
        # Malformed messages: the wrong kind, a frame whose pixels do not match its size, garbage.
        cmd.put(msg("frame", action="start", track="raw1"))
        fpub.put(msg("frame", encoding="rgb8", data=b"xx", depth=None, camera="rawcam", frame_id=999, stamp_ns=0,
                     K=arr(K, "<f8"), width=w, height=h, publish_ns=0))
        ipub.put(b"not msgpack at all")
        time.sleep(1.0)
    print(json.dumps(poses))
    print("modules:", sorted(m.split(".")[0] for m in sys.modules if m.split(".")[0] == "rbpose"))
''')


@pytest.mark.slow
def test_a_client_written_from_the_document_drives_a_deployment(mustard_model, tmp_path):
    from live_stack import live_stack

    from rbpose.common.geometry import matrix_to_quaternion
    from rbpose.scene.synth import SynthConfig, SyntheticScene

    scene = SyntheticScene(["006_mustard_bottle"], 8, seed=4, config=SynthConfig(jpeg_quality=None))
    frames = [scene.frame(i) for i in range(len(scene))]
    scene.close()
    np.savez(tmp_path / "frames.npz", rgb=np.stack([f.rgb for f in frames]), K=frames[0].K)
    T0 = frames[0].objects[0].T_cam_obj
    script = tmp_path / "raw_client.py"
    script.write_text(RAW_CLIENT)
    with live_stack([mustard_model]) as stack:
        out = subprocess.run(
            [sys.executable, str(script), stack.endpoint, str(tmp_path / "frames.npz"),
             json.dumps(matrix_to_quaternion(T0[:3, :3]).tolist()), json.dumps(T0[:3, 3].tolist())],
            capture_output=True, text=True, timeout=240,
        )
        assert out.returncode == 0, out.stderr[-3000:]
        poses_line, modules_line = out.stdout.strip().splitlines()[-2:]
        assert modules_line == "modules: []", "the raw client must not import rbpose"
        poses = json.loads(poses_line)
        assert sorted({p[0] for p in poses}) == list(range(len(frames)))
        last = max(poses, key=lambda p: p[0])
        assert last[1] == "ok" and np.linalg.norm(np.array(last[3]) - frames[-1].objects[0].T_cam_obj[:3, 3]) < 0.05
        # The malformed messages were refused and counted, and nothing else broke.
        assert wait_until(lambda: stack.filter.bad.counts.get("track_command", 0) >= 1
                          and stack.filter.bad.counts.get("frame_info", 0) >= 1, 10), stack.filter.bad.counts
        assert wait_until(lambda: stack.gpu.bad.counts.get("frame", 0) >= 1, 10), stack.gpu.bad.counts
        assert "raw1" in stack.filter.tracks
