"""``rbpose view --foxglove``: a plain WebSocket client speaking the Foxglove WebSocket protocol receives every
channel (image, calibration, transform, scene entity, stats) while a real camera and tracker run.

Real components: the ``rbpose view`` and ``rbpose camera`` processes, the GPU and filter workers of
tests/client/live_stack.py on a loopback Zenoh bus, the foxglove-sdk server, and a ``websockets`` client that
decodes each channel with the schema the server advertised (protobuf descriptors, JSON Schema).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import struct
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import cv2
import numpy as np
import pytest
from busutil import wait_until
from live_stack import free_port, live_stack, models_env

from rbpose.common.bus import FifoSubscriber, LivelinessWatcher
from rbpose.proto import FrameInfo, keys
from rbpose.services.tools import view
from rbpose.services.tools.foxglove_bridge import STATUS_CODES, FoxgloveBridge, decimate_mesh
from rbpose.services.tools.view import STATUS_COLOURS, MeshCache, ViewInputError

OBJECT = "006_mustard_bottle"
REPO = Path(__file__).resolve().parents[3]
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 servers accept (the older foxglove.websocket.v1 is refused)


class FoxgloveClient:
    """A minimal Foxglove WebSocket client: reads ``serverInfo`` and ``advertise``, subscribes to every channel it
    is told about, and decodes binary ``messageData`` (opcode 1: subscription id u32, log time u64, payload) with
    the advertised schema. ``messages[topic]`` holds ``(log_time_ns, decoded)``."""

    def __init__(self, port: int, timeout: float = 30.0) -> None:
        from websockets.sync.client import connect

        self._stack = ExitStack()

        def connected():
            try:
                return self._stack.enter_context(
                    connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5))
            except OSError:  # not listening yet
                return None

        self.ws = wait_until(connected, timeout, step=0.2, what=f"the Foxglove WebSocket server on port {port}")
        assert self.ws.subprotocol == SUBPROTOCOL
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.decoders: dict[int, object] = {}
        self.by_subscription: dict[int, int] = {}
        self.messages: dict[str, list] = {}
        self.statuses: list[dict] = []  # the server's status ops (e.g. a refused subscription), for diagnosis
        self.resubscribed: list[str] = []

    def _decoder(self, ch: dict):
        if ch["encoding"] == "json":
            assert ch["schemaEncoding"] == "jsonschema"
            json.loads(ch["schema"])  # a JSON Schema
            return json.loads
        assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf", ch
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))
        return cls.FromString

    def pump(self, timeout: float) -> None:
        """Handle what arrives within ``timeout`` seconds."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            try:
                msg = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            if isinstance(msg, str):
                op = json.loads(msg)
                if op["op"] == "serverInfo":
                    self.server_info = op
                elif op["op"] == "status":
                    self.statuses.append(op)
                elif op["op"] == "advertise":
                    subs = []
                    for ch in op["channels"]:
                        if ch["id"] not in self.channels:
                            self.channels[ch["id"]] = ch
                            self.decoders[ch["id"]] = self._decoder(ch)
                            sub_id = len(self.by_subscription) + 1
                            self.by_subscription[sub_id] = ch["id"]
                            subs.append({"id": sub_id, "channelId": ch["id"]})
                    if subs:
                        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                opcode, sub_id, log_time = struct.unpack_from("<BIQ", msg, 0)
                if opcode != 1:
                    continue
                cid = self.by_subscription[sub_id]
                topic = self.channels[cid]["topic"]
                self.messages.setdefault(topic, []).append((log_time, self.decoders[cid](msg[13:])))

    def resubscribe_silent(self, topics) -> None:
        """Subscribe again to advertised ``topics`` that have delivered nothing (recorded in ``resubscribed``): a
        subscription the server took before the channel was ready for this client is otherwise never served."""
        subs = []
        for sub_id, cid in list(self.by_subscription.items()):
            topic = self.channels[cid]["topic"]
            if topic in topics and not self.messages.get(topic):
                self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [sub_id]}))
                del self.by_subscription[sub_id]
                new_id = max([*self.by_subscription, sub_id]) + 1
                self.by_subscription[new_id] = cid
                subs.append({"id": new_id, "channelId": cid})
                self.resubscribed.append(topic)
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def pump_until(self, pred, timeout: float = 30.0) -> bool:
        """Handle what arrives until ``pred()`` holds (at most ``timeout`` s); returns whether it does."""
        end = time.monotonic() + timeout
        while not pred() and (left := end - time.monotonic()) > 0:
            self.pump(min(0.2, left))
        return bool(pred())

    def close(self) -> None:
        self._stack.close()


# --------------------------------------------------------------------------------------------- pure parts


def test_decimate_mesh_keeps_the_shape_within_the_face_budget():
    verts, faces = MeshCache().get(OBJECT)
    v, f = decimate_mesh(verts, faces, max_faces=1500)
    assert 200 <= len(f) <= 1500 < len(faces)
    assert f.min() == 0 and f.max() == len(v) - 1  # compact: every vertex used
    assert np.all(f[:, 0] != f[:, 1]) and np.all(f[:, 1] != f[:, 2]) and np.all(f[:, 0] != f[:, 2])
    extent = np.ptp(verts, axis=0).max()
    assert np.allclose(v.min(0), verts.min(0), atol=0.05 * extent)  # the bounding box survives
    assert np.allclose(v.max(0), verts.max(0), atol=0.05 * extent)
    small_v, small_f = decimate_mesh(verts, faces[:10], max_faces=1500)  # small enough: kept as it is
    assert len(small_f) == 10 and np.allclose(small_v[small_f], verts[faces[:10]])
    with pytest.raises(ValueError, match="faces"):
        decimate_mesh(verts, faces + len(verts))
    with pytest.raises(ValueError, match="max_faces"):
        decimate_mesh(verts, faces, max_faces=0)


def test_foxglove_arguments_are_checked():
    parser = argparse.ArgumentParser()
    view.add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(["--foxglove", "--png-dir", "x"])
    with pytest.raises(ViewInputError, match="--port"):
        FoxgloveBridge(port=70000)
    with pytest.raises(ViewInputError, match="JPEG"):
        FoxgloveBridge(port=0, jpeg_quality=0)
    with pytest.raises(ValueError, match="camera"):
        view.run(parser.parse_args(["--foxglove", "--camera", "bad/id", "--port", "0"]))
    held = FoxgloveBridge(port=0)
    try:  # a port already served: a clear error, not a traceback from the SDK
        with pytest.raises(ViewInputError, match=str(held.port)):
            FoxgloveBridge(port=held.port)
    finally:
        held.close()


def test_layout_example_uses_the_bridge_topics():
    layout = json.loads((REPO / "examples" / "foxglove_layout.json").read_text())
    text = json.dumps(layout["configById"])
    for topic in ("/cam/cam0/image", "/cam/cam0/calibration", "/cam/cam0/objects", "/track/demo/stats"):
        assert topic in text, topic
    panels = set(layout["configById"])
    assert {p.split("!")[0] for p in panels} >= {"Image", "3D", "Plot"}

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)


# --------------------------------------------------------------------------------------------- live


def test_foxglove_view_serves_every_channel_while_a_camera_and_tracker_run(tmp_path, mustard_model):
    from rbpose.client import TrackerClient
    from rbpose.scene.synth import SyntheticScene
    from rbpose.services import camera

    size = (320, 240)
    scene_args = ["--objects", OBJECT, "--frames", "40", "--fps", "10", "--seed", "1", "--width", str(size[0]),
                  "--height", str(size[1])]
    parser = argparse.ArgumentParser()
    camera.add_arguments(parser)
    scene = SyntheticScene([OBJECT], 40, seed=1, config=camera.synthetic_config_from_args(parser.parse_args(
        scene_args)))
    T0 = scene.poses(0)[0]
    scene.close()
    port = free_port()
    with models_env([mustard_model], tmp_path / "models") as models, live_stack([mustard_model]) as stack:
        env = dict(os.environ, RBPOSE_ZENOH_CONNECT=stack.endpoint, RBPOSE_ZENOH_LISTEN="tcp/127.0.0.1:0",
                   RBPOSE_ZENOH_MULTICAST="0", RBPOSE_MODELS=str(models), PYTHONUNBUFFERED="1")
        consumers = LivelinessWatcher(stack.session, "consumer")
        infos = FifoSubscriber(stack.session, keys.frame_info("cam0"))
        viewer = subprocess.Popen([sys.executable, "-m", "rbpose.services.cli", "view", "--foxglove", "--port",
                                   str(port), "--duration", "120"], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        cam = None
        client = None
        try:
            assert consumers.wait_for(1, 60), "the viewer did not come up"
            client = FoxgloveClient(port)
            assert client.pump_until(lambda: client.server_info is not None), "no serverInfo from the server"
            assert client.server_info["name"] == "rbpose"
            with TrackerClient(session=stack.session) as tracker:
                tracker.wait_ready(20)
                poses = tracker.poses(track="t0")
                tracker.start("t0", OBJECT, "cam0", pose=T0, image_size=size)
                assert tracker.wait_track("t0", timeout=10)
                cam = subprocess.Popen([sys.executable, "-m", "rbpose.services.cli", "camera", *scene_args,
                                        "--loop", "--wait-roles", "consumer"], env=env, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.PIPE, text=True)
                wanted = ("/cam/cam0/image", "/cam/cam0/calibration", "/tf", "/cam/cam0/objects", "/track/t0/stats")
                end = time.monotonic() + 90
                retry_at = time.monotonic() + 20
                while time.monotonic() < end and not all(len(client.messages.get(t, [])) >= 5 for t in wanted):
                    client.pump(0.2)
                    if time.monotonic() > retry_at and any(client.messages.get(t) for t in wanted):
                        retry_at = float("inf")  # once: data flows, but some channel has given nothing in 20 s
                        client.resubscribe_silent(wanted)
                    assert viewer.poll() is None, viewer.stderr.read()[-3000:]
                    assert cam.poll() is None, cam.stderr.read()[-3000:]
                cam.terminate()  # the looping camera stops on SIGTERM, with exit code 0
                assert cam.wait(30) == 0, cam.stderr.read()[-3000:]
                client.pump(1.0)
                by_stamp = {}
                while (p := poses.get(timeout=0.5)) is not None:
                    by_stamp[p.stamp_ns] = p
            frames = {}
            while (item := infos.get(timeout=0)) is not None:
                f = FrameInfo.decode(item[1])
                frames[f.stamp_ns] = f
        finally:
            if client is not None:
                client.close()
            for p in (viewer, cam):
                if p is not None and p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(20)
                    except subprocess.TimeoutExpired:
                        p.kill()
    counts = {t: len(client.messages.get(t, [])) for t in wanted}
    advertised = sorted(ch["topic"] for ch in client.channels.values())
    assert all(n >= 5 for n in counts.values()), (counts, "advertised", advertised, "statuses", client.statuses[-5:],
                                                  "resubscribed", client.resubscribed)
    if client.resubscribed:  # (known intermittent: one channel served nothing until subscribed again)
        print(f"foxglove test: resubscribed {client.resubscribed}; statuses {client.statuses[-5:]}")
    assert by_stamp and frames

    for log_time, img in client.messages["/cam/cam0/image"]:
        assert img.format == "jpeg" and img.frame_id == "cam0"
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == log_time and log_time in frames
        rgb = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
        assert rgb.shape == (size[1], size[0], 3)
    for log_time, cal in client.messages["/cam/cam0/calibration"]:
        assert (cal.frame_id, cal.width, cal.height) == ("cam0", *size)
        assert np.allclose(np.reshape(cal.K, (3, 3)), frames[log_time].K)
        assert np.allclose(np.reshape(cal.P, (3, 4))[:, :3], frames[log_time].K)

    matched = 0
    for log_time, tf in client.messages["/tf"]:
        p = by_stamp.get(log_time)
        if p is None:
            continue  # a pose the tracker client missed (latest-wins on its side)
        matched += 1
        assert (tf.parent_frame_id, tf.child_frame_id) == ("cam0", "t0")
        assert np.allclose([tf.translation.x, tf.translation.y, tf.translation.z], p.translation_m, atol=1e-9)
        q = np.array([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z])
        assert np.allclose(q, p.quaternion_wxyz, atol=1e-9)
    assert matched >= 5, matched

    statuses = set()
    for log_time, update in client.messages["/cam/cam0/objects"]:
        (entity,) = update.entities
        assert (entity.id, entity.frame_id, entity.frame_locked) == ("t0", "t0", True)
        (tri,) = entity.triangles
        assert 100 <= len(tri.indices) // 3 <= 2000 and len(tri.indices) % 3 == 0 and len(tri.points) > 50
        p = by_stamp.get(log_time)
        if p is not None:
            statuses.add(p.status)
            expected = np.array(STATUS_COLOURS[p.status]) / 255.0
            assert np.allclose([tri.color.r, tri.color.g, tri.color.b], expected, atol=1e-6), p.status
    assert statuses, "no scene entity matched a pose"

    for log_time, stats in client.messages["/track/t0/stats"]:
        assert stats["track"] == "t0" and stats["camera"] == "cam0" and "total" in stats["latency_ms"]
        assert stats["status_code"] == STATUS_CODES[stats["status"]]
        p = by_stamp.get(log_time)
        if p is not None:
            assert (stats["status"], stats["frame_id"]) == (p.status, p.frame_id)
            assert stats["confidence"] == pytest.approx(p.confidence)

    summary = json.loads(viewer.stdout.read().strip().splitlines()[-1])
    assert summary["cameras"] == ["cam0"] and summary["tracks"] == ["t0"] and summary["frames_sent"] >= 5
