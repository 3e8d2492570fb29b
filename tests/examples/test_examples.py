"""Every example in ``examples/`` runs here against real services (a GPU worker and a filter worker in this
process, on loopback, multicast off) on a rendered video; the ROS 2 mapping is also checked field by field."""

from __future__ import annotations

import io
import json
import os
import re
import select
import struct
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
from busutil import wait_for_matching, wait_until
from live_stack import REPO, free_port, live_stack, load_example, models_env, render_clip

from rbpose.client import CameraClient, PoseEstimate, TrackerClient
from rbpose.proto.messages import TRACK_STATUSES

MUSTARD = "006_mustard_bottle"
SECOND_OBJECT = "003_cracker_box"  # the second_model fixture's object
publish_video = load_example("publish_video")
print_poses = load_example("print_poses")
track_two_objects = load_example("track_two_objects")
ros2_bridge = load_example("ros2_bridge")


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return render_clip(tmp_path_factory.mktemp("clip") / "two.mp4", [MUSTARD, SECOND_OBJECT], n_frames=40)


@pytest.fixture(scope="module")
def stack(mustard_model, second_model, tmp_path_factory):
    folders = [mustard_model, second_model]
    with models_env(folders, tmp_path_factory.mktemp("models")), live_stack(folders) as st:
        yield st


def _start(client: TrackerClient, track: str, camera: str, T0: np.ndarray) -> None:
    client.wait_ready(10)
    client.start(track, MUSTARD, camera, pose=T0)
    client.wait_track(track, timeout=10)


def _in_image(box: tuple[float, float, float, float], width: int = 640, height: int = 480) -> tuple[float, ...]:
    x, y, w, h = box
    x0, y0, x1, y1 = max(0.0, x), max(0.0, y), min(width - 1.0, x + w), min(height - 1.0, y + h)
    return (x0, y0, x1 - x0, y1 - y0)


def _estimate(**overrides) -> PoseEstimate:
    fields = dict(track="cam-1.t", object=MUSTARD, camera="cam-1", frame_id=4, stamp_ns=1_700_000_001_250_000_000,
                  quaternion_wxyz=np.array([0.5, 0.5, -0.5, 0.5]), translation_m=np.array([0.05, -0.02, 0.8]),
                  covariance=np.diag([1e-4, 2e-4, 9e-4, 1e-2, 2e-2, 3e-2]), confidence=0.91, status="ok")
    fields.update(overrides)
    return PoseEstimate(**fields)


def _wait_for_line(stream, text: str, timeout: float) -> bool:
    """Read ``stream`` (a text pipe) until a line containing ``text`` arrives, at most ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ready, _, _ = select.select([stream], [], [], max(0.0, end - time.monotonic()))
        if not ready:
            return False
        line = stream.readline()
        if not line:
            return False
        if text in line:
            return True
    return False


# -- publish_video + print_poses --------------------------------------------------------------------------------
def test_publish_video_and_print_poses(stack, clip):
    out = io.StringIO()
    ready = threading.Event()
    printed: list[int] = []
    with TrackerClient(stack.conf) as client:
        _start(client, "vid.mustard", "vid", clip.T0[MUSTARD])
        printer = threading.Thread(
            target=lambda: printed.append(
                print_poses.main(stack.conf, track="vid.mustard", count=8, duration=30, out=out, ready=ready)
            ),
            daemon=True,
        )
        printer.start()
        assert ready.wait(10)
        n = publish_video.main(stack.conf, clip.path, camera="vid", fps=20)
        printer.join(15)
        client.stop("vid.mustard")
    assert n == len(clip.frames)
    assert not printer.is_alive() and printed == [8], "print_poses must stop after --count estimates"
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    assert len(records) == 8
    first = records[0]
    assert set(first) == {"track", "object", "camera", "frame_id", "stamp_ns", "status", "confidence",
                          "quaternion_wxyz", "translation_m", "covariance", "latency_ms"}
    assert (first["track"], first["object"], first["camera"]) == ("vid.mustard", MUSTARD, "vid")
    for r in records:
        assert r["status"] in TRACK_STATUSES and len(r["quaternion_wxyz"]) == 4 and len(r["translation_m"]) == 3
        assert np.asarray(r["covariance"]).shape == (6, 6)
        # Stamps follow the video's timeline at the requested 20 frames per second.
        assert r["stamp_ns"] - first["stamp_ns"] == round((r["frame_id"] - first["frame_id"]) * 1e9 / 20)
    # The default intrinsics: f = 600 px at 640 px width, principal point at the centre.
    assert np.allclose(publish_video.video_intrinsics(640, 480), [[600, 0, 319.5], [0, 600, 239.5], [0, 0, 1]])
    with pytest.raises(FileNotFoundError, match="not found"):
        publish_video.main(stack.conf, clip.path.with_name("missing.mp4"))


def test_examples_run_as_scripts(stack, clip):
    """The argparse blocks with the standard connection flags, as a user runs them."""
    flags = ["--connect", stack.endpoint, "--listen", "tcp/127.0.0.1:0", "--no-multicast"]
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}
    env.pop("RBPOSE_CONFIG", None)

    def script(name: str, *args: str, **kw) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, str(REPO / "examples" / f"{name}.py"), *args], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)

    helps = [script(name, "--help") for name in ("publish_video", "print_poses", "track_two_objects", "ros2_bridge")]
    printer = script("print_poses", *flags, "--camera", "scr", "--count", "3", "--duration", "60")
    assert _wait_for_line(printer.stderr, "listening", 30), "print_poses.py did not start listening"
    with TrackerClient(stack.conf) as client:
        _start(client, "scr.mustard", "scr", clip.T0[MUSTARD])
        publisher = script("publish_video", str(clip.path), *flags, "--camera", "scr", "--fps", "20")
        _, err = publisher.communicate(timeout=60)
        assert publisher.returncode == 0, err
        assert f"published {len(clip.frames)} frames" in err
        stdout, err = printer.communicate(timeout=30)
        client.stop("scr.mustard")
    assert printer.returncode == 0, err
    lines = [json.loads(line) for line in stdout.splitlines()]
    assert len(lines) == 3 and all(r["camera"] == "scr" for r in lines)
    for h in helps:
        stdout, err = h.communicate(timeout=60)
        assert h.returncode == 0 and "--connect" in stdout and "--mode" in stdout, err


def test_readme_example_runs(stack, clip, tmp_path):
    """The README's "Use it from your code" snippet, run as written: only the capture device becomes the clip,
    and the connection comes from the environment (the same loader as the services)."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Use it from your code", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert "cv2.VideoCapture(0)" in code
    script = tmp_path / "readme_example.py"
    script.write_text(code.replace("cv2.VideoCapture(0)", f"cv2.VideoCapture({str(clip.path)!r})"))
    env = {**os.environ, "RBPOSE_ZENOH_CONNECT": stack.endpoint, "RBPOSE_ZENOH_LISTEN": "tcp/127.0.0.1:0",
           "RBPOSE_ZENOH_MULTICAST": "0"}
    env.pop("RBPOSE_CONFIG", None)
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines and all(line.split()[0] in TRACK_STATUSES for line in lines), out.stdout
    with TrackerClient(stack.conf) as client:
        assert wait_until(lambda: client.tracks() == [], 5), "the README example stops its track"


# -- track_two_objects --------------------------------------------------------------------------------------------
def test_track_two_objects_writes_a_video_with_both_tracks(stack, clip, tmp_path):
    boxes = [_in_image(clip.box0[MUSTARD]), _in_image(clip.box0[SECOND_OBJECT])]
    summary = track_two_objects.main(stack.conf, clip.path, (MUSTARD, SECOND_OBJECT), tmp_path / "two.mp4",
                                     boxes=boxes, camera="two", fps=15, K=clip.K)
    n = len(clip.frames)
    assert summary["frames"] == n and summary["written"] == n
    tracks = [f"two.{MUSTARD}", f"two.{SECOND_OBJECT}"]
    for t in tracks:
        assert summary["poses"][t] >= 5, summary
        assert set(summary["statuses"][t]) <= set(TRACK_STATUSES)
    cap = cv2.VideoCapture(summary["out"])
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    cap.release()
    assert len(frames) == n and frames[0].shape == (480, 640, 3)
    with TrackerClient(stack.conf) as client:
        assert wait_until(lambda: [t["track"] for t in client.tracks()] == [], 5), "the example stops its tracks"


def test_draw_estimates_draws_axes_and_labels(tmp_path):
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    black = np.zeros((480, 640, 3), np.uint8)
    ok = _estimate(quaternion_wxyz=np.array([1.0, 0, 0, 0]), translation_m=np.array([0.0, 0.0, 0.6]))
    drawn = track_two_objects.draw_estimates(black, K, [ok, None], axis_length_m=0.1)
    assert not black.any(), "the input frame is not modified"
    # x axis (red) runs right of the principal point, y (green) below it.
    assert drawn[240, 330:400, 0].max() > 200 and drawn[240, 330:400, 1].max() < 100
    assert drawn[250:320, 320, 1].max() > 200
    assert drawn[5:60, 5:200].any(), "labels at the top left"
    lost = track_two_objects.draw_estimates(black, K, [_estimate(status="lost", translation_m=np.array([0, 0, 0.6])),
                                                       None])
    assert not lost[100:, :].any(), "no axes for a lost track"
    sink = track_two_objects._FrameSink(tmp_path / "pngs", 15.0, (640, 480))
    sink.write(drawn)
    sink.close()
    assert cv2.imread(str(tmp_path / "pngs" / "000000.png")).shape == (480, 640, 3)


# -- ros2_bridge --------------------------------------------------------------------------------------------------
def test_ros2_mapping_of_a_pose_estimate():
    cov = np.diag([1e-4, 2e-4, 9e-4, 1e-2, 2e-2, 3e-2])
    cov[0, 4] = cov[4, 0] = 3e-5  # x with rotation about Y: must land at row 0 column 4 (index 4) and index 24
    est = _estimate(covariance=cov)
    msg = ros2_bridge.pose_with_covariance_stamped(est)
    assert msg["header"] == {"stamp": {"sec": 1_700_000_001, "nanosec": 250_000_000}, "frame_id": "cam_1_optical_frame"}
    pose = msg["pose"]["pose"]
    assert pose["orientation"] == {"x": 0.5, "y": -0.5, "z": 0.5, "w": 0.5}, "ROS order is x, y, z, w"
    assert pose["position"] == {"x": 0.05, "y": -0.02, "z": 0.8}
    c = msg["pose"]["covariance"]
    assert len(c) == 36 and c[4] == c[24] == 3e-5 and c[0] == 1e-4 and c[35] == 3e-2
    arr = ros2_bridge.detection3d_array(est)
    det = arr["detections"][0]
    assert arr["header"] == det["header"] == msg["header"]
    assert det["id"] == "cam-1.t" and det["results"][0]["hypothesis"] == {"class_id": MUSTARD, "score": 0.91}
    assert det["results"][0]["pose"] == msg["pose"]
    centre, extents = ros2_bridge.object_box(MUSTARD)
    expected = est.matrix()[:3, :3] @ np.asarray(centre) + est.translation_m
    b = det["bbox"]
    assert np.allclose([b["center"]["position"][k] for k in "xyz"], expected)
    assert b["center"]["orientation"] == pose["orientation"]
    assert [b["size"][k] for k in "xyz"] == list(extents)
    unknown = ros2_bridge.detection3d_array(_estimate(object="not_an_object", confidence=-0.2))["detections"][0]
    assert unknown["bbox"]["size"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    assert unknown["results"][0]["hypothesis"]["score"] == 0.0, "a negative similarity clips to score 0"
    assert ros2_bridge.pose_key("rbpose", "cam-1.t") == "rbpose/cam_1_t/pose"
    assert ros2_bridge.detections_key("robot1/rbpose", "7cam") == "robot1/rbpose/n7cam/detections"
    assert ros2_bridge.ros_name("a..b__c") == "a_b_c"
    with pytest.raises(ValueError, match="prefix"):
        ros2_bridge.main(None, prefix="/rbpose", encoding="json")


def test_ros2_cdr_layout_matches_the_ros_wire_format():
    pytest.importorskip("pycdr2")
    est = _estimate()
    msg = ros2_bridge.pose_with_covariance_stamped(est)
    data = ros2_bridge.to_cdr(ros2_bridge.POSE_TYPE, msg)
    # Hand-built CDR (little endian, encapsulation 00 01 00 00; alignment counted from the end of that header):
    frame = b"cam_1_optical_frame\x00"
    body = struct.pack("<iII", 1_700_000_001, 250_000_000, len(frame)) + frame
    body += b"\x00" * (-len(body) % 8)
    p, o = msg["pose"]["pose"]["position"], msg["pose"]["pose"]["orientation"]
    body += struct.pack("<7d", p["x"], p["y"], p["z"], o["x"], o["y"], o["z"], o["w"])
    body += struct.pack("<36d", *msg["pose"]["covariance"])
    assert data == b"\x00\x01\x00\x00" + body
    arr = ros2_bridge.detection3d_array(est)
    back = ros2_bridge.Detection3DArray.deserialize(ros2_bridge.to_cdr(ros2_bridge.DETECTIONS_TYPE, arr))
    det = back.detections[0]
    assert back.header.frame_id == "cam_1_optical_frame" and det.id == "cam-1.t"
    assert det.results[0].hypothesis.class_id == MUSTARD and det.results[0].pose.pose.orientation.w == 0.5
    assert list(det.results[0].pose.covariance) == msg["pose"]["covariance"]
    with pytest.raises(ValueError, match="unknown ROS type"):
        ros2_bridge.to_cdr("std_msgs/msg/String", {})


def test_ros2_bridge_forwards_live_poses(stack, clip):
    encoding = "cdr" if ros2_bridge.HAVE_CDR else "json"
    received: list[tuple[str, bytes]] = []
    estimates: list[PoseEstimate] = []
    ready = threading.Event()
    forwarded: list[int] = []
    with TrackerClient(stack.conf) as client, CameraClient("ros", stack.conf) as cam:
        sink = client.session.declare_subscriber("rbtest/**", lambda s: received.append(
            (str(s.key_expr), s.payload.to_bytes())))
        direct = client.on_pose(estimates.append, camera="ros")
        _start(client, "ros.mustard", "ros", clip.T0[MUSTARD])
        bridge = threading.Thread(target=lambda: forwarded.append(ros2_bridge.main(
            stack.conf, prefix="rbtest", camera="ros", encoding=encoding, statuses=TRACK_STATUSES, count=5,
            duration=30, ready=ready)), daemon=True)
        bridge.start()
        assert ready.wait(10)
        wait_for_matching(cam, what="the GPU worker")
        # Lockstep: the next frame once this one's pose is in (through the client's own subscription). The bridge
        # forwards the first 5 poses that reach it, whichever they are (its subscription may reach the filter's
        # session a few frames late).
        for i, rgb in enumerate(clip.frames):
            stamp = 2_000_000_000 + i * 66_666_667
            cam.publish(rgb, clip.K, stamp_ns=stamp)
            wait_until(lambda stamp=stamp: any(e.stamp_ns == stamp for e in estimates) or not bridge.is_alive(), 30,
                       what=f"the pose of frame {i}")
            if not bridge.is_alive():
                break
        bridge.join(15)
        client.stop("ros.mustard")
        assert wait_until(lambda: len(received) >= 10, 5)
        sink.undeclare()
        direct.close()
    assert forwarded == [5]
    keys = {k for k, _ in received}
    assert keys == {"rbtest/ros_mustard/pose", "rbtest/ros/detections"}, keys
    by_stamp = {e.stamp_ns: e for e in estimates}
    poses = [payload for k, payload in received if k.endswith("/pose")]
    assert len(poses) == 5
    for payload in poses:
        if encoding == "cdr":
            m = ros2_bridge.PoseWithCovarianceStamped.deserialize(payload)
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            frame_id, o, p, cov = m.header.frame_id, m.pose.pose.orientation, m.pose.pose.position, m.pose.covariance
            q_xyzw, t = [o.x, o.y, o.z, o.w], [p.x, p.y, p.z]
        else:
            m = json.loads(payload)
            stamp = m["header"]["stamp"]["sec"] * 1_000_000_000 + m["header"]["stamp"]["nanosec"]
            frame_id, cov = m["header"]["frame_id"], m["pose"]["covariance"]
            q_xyzw = [m["pose"]["pose"]["orientation"][k] for k in "xyzw"]
            t = [m["pose"]["pose"]["position"][k] for k in "xyz"]
        est = by_stamp[stamp]
        assert frame_id == "ros_optical_frame"
        assert np.allclose(q_xyzw, np.roll(est.quaternion_wxyz, -1)) and np.allclose(t, est.translation_m)
        assert np.allclose(np.reshape(cov, (6, 6)), est.covariance)


def test_scripts_fail_clearly_without_services(clip):
    """No GPU worker: track_two_objects raises NotReachableError with the standard message (short timeout)."""
    from busutil import peer_config

    from rbpose.client import NotReachableError

    conf = peer_config(f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(NotReachableError, match="no GPU worker and no filter worker"):
        track_two_objects.main(conf, clip.path, (MUSTARD, SECOND_OBJECT), clip.path.with_suffix(".out.mp4"),
                               wait_ready_s=0.3)
