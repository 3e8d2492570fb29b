"""The protocol document is generated from the declarations and is current; a client written from it alone
(zenoh + msgpack + numpy, no rbpose) drives a real deployment."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import textwrap
import threading
import time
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
    import json, sys, threading, time
    import msgpack, numpy as np, zenoh

    endpoint, frames_file, q, t = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.loads(sys.argv[4])
    P = "rbpose/@v1"

    def arr(a, dtype):
        a = np.ascontiguousarray(a, dtype=dtype)
        return {"dtype": np.dtype(dtype).str, "shape": list(a.shape), "data": a.tobytes()}

    def msg(kind, **fields):
        return msgpack.packb({"k": kind, "v": 1, **fields}, use_bin_type=True)

    def wait_matched(*publishers, timeout=30.0):
        """Until each publisher reaches a subscriber (zenoh's matching status; declarations travel asynchronously)."""
        end = time.monotonic() + timeout
        for pub in publishers:
            matched = threading.Event()
            listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
            assert pub.matching_status.matching or matched.wait(max(0.0, end - time.monotonic())), pub.key_expr
            listener.undeclare()

    def hosted(track, timeout=30.0):
        """Whether a filter lists ``track`` in its tracks queryable (a track_list reply) within ``timeout`` s."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for reply in s.get(P + "/filter/*/tracks", timeout=2.0):
                if reply.ok is not None:
                    m = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
                    if m["k"] == "track_list" and any(t["track"] == track for t in m["tracks"]):
                        return True
        return False

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    data = np.load(frames_file)
    rgb, K = data["rgb"], data["K"]
    poses = []
    arrived = threading.Condition()
    with zenoh.open(conf) as s:
        def on_pose(sample):
            m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            assert m["k"] == "pose_estimate" and m["v"] == 1
            quat = np.frombuffer(m["quaternion_wxyz"]["data"], m["quaternion_wxyz"]["dtype"])
            trans = np.frombuffer(m["translation_m"]["data"], m["translation_m"]["dtype"])
            with arrived:
                poses.append((m["frame_id"], m["status"], quat.tolist(), trans.tolist()))
                arrived.notify_all()
        sub = s.declare_subscriber(P + "/track/raw1/pose", on_pose)
        cmd = s.declare_publisher(P + "/track/raw1/cmd")
        fpub = s.declare_publisher(P + "/cam/rawcam/frame")
        ipub = s.declare_publisher(P + "/cam/rawcam/info")
        wait_matched(cmd, fpub, ipub)  # the filter and the GPU worker listen
        cmd.put(msg("track_command", action="start", track="raw1", object="006_mustard_bottle", camera="rawcam",
                    bbox=None, quaternion_wxyz=arr(q, "<f8"), translation_m=arr(t, "<f8"), image_size=None,
                    params=None, stamp_ns=time.time_ns(), seq=1))
        assert hosted("raw1"), "no filter took the track"
        h, w = rgb.shape[1:3]
        for i in range(len(rgb)):
            common = dict(camera="rawcam", frame_id=i, stamp_ns=i * 33_333_333, K=arr(K, "<f8"), width=w, height=h,
                          publish_ns=time.time_ns())
            fpub.put(msg("frame", encoding="rgb8", data=rgb[i].tobytes(), depth=None, **common))
            ipub.put(msg("frame_info", **common))
            with arrived:  # lockstep: the next frame once this one's pose is in
                arrived.wait_for(lambda: any(p[0] == i for p in poses), timeout=20)
        # Malformed messages: the wrong kind, a frame whose pixels do not match its size, garbage.
        cmd.put(msg("frame", action="start", track="raw1"))
        fpub.put(msg("frame", encoding="rgb8", data=b"xx", depth=None, camera="rawcam", frame_id=999, stamp_ns=0,
                     K=arr(K, "<f8"), width=w, height=h, publish_ns=0))
        ipub.put(b"not msgpack at all")
        print(json.dumps(poses))
        print("modules:", sorted(m.split(".")[0] for m in sys.modules if m.split(".")[0] == "rbpose"), flush=True)
        sys.stdin.read()  # the session stays open until the test has seen the malformed messages counted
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
    errors = tmp_path / "raw_client.err"
    with live_stack([mustard_model]) as stack, open(errors, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, str(script), stack.endpoint, str(tmp_path / "frames.npz"),
             json.dumps(matrix_to_quaternion(T0[:3, :3]).tolist()), json.dumps(T0[:3, 3].tolist())],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True,
        )
        try:
            lines = _lines_until(proc, "modules:", timeout=240)
            assert lines and lines[-1].startswith("modules:"), errors.read_text()[-3000:]
            _check_raw_client(lines, frames, stack)
            proc.stdin.close()  # the client closes its session and exits
            assert proc.wait(60) == 0, errors.read_text()[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _lines_until(proc: subprocess.Popen, prefix: str, timeout: float) -> list[str]:
    """Lines of ``proc``'s stdout up to the first that starts with ``prefix`` (fewer if it ends first, or after
    ``timeout`` s)."""
    lines: queue.Queue[str | None] = queue.Queue()
    threading.Thread(target=lambda: ([lines.put(ln.rstrip("\n")) for ln in proc.stdout], lines.put(None)),
                     daemon=True).start()
    out: list[str] = []
    end = time.monotonic() + timeout
    while not (out and out[-1].startswith(prefix)):
        try:
            line = lines.get(timeout=max(0.0, end - time.monotonic()))
        except queue.Empty:
            break
        if line is None:
            break
        out.append(line)
    return out


def _check_raw_client(lines: list[str], frames, stack) -> None:
    poses_line, modules_line = lines[-2:]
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
