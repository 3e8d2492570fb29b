"""``rbpose view``: frames and poses matched by frame id, drawn and written as PNGs / MP4 (real Zenoh on loopback,
a real camera publisher, hand-published PoseEstimate messages; no mocks)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from busutil import hub_config, wait_for_matching, wait_until

from rbpose.common.bus import FifoSubscriber, LivelinessWatcher, data_publisher, session
from rbpose.common.geometry import project_points, quaternion_to_matrix
from rbpose.proto import GroundTruth, PoseEstimate, keys
from rbpose.services.tools import view
from rbpose.services.tools.view import FramePoseMatcher, MatchedFrame, MeshCache, ViewInputError, draw_poses

OBJECT = "006_mustard_bottle"
W, H = 320, 240
K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 150.0], [0.0, 0.0, 1.0]])
ORANGE = view.STATUS_COLOURS["initialising"]  # not an axis colour, so outline pixels can be told apart


def _pose(frame_id: int, track: str = "t0", x: float = 0.0, status: str = "initialising",
          q=(1.0, 0.0, 0.0, 0.0), t=None, camera: str = "cam0") -> PoseEstimate:
    t = np.array([x, -0.05, 0.6]) if t is None else np.asarray(t, float)
    return PoseEstimate(track, OBJECT, camera, frame_id, 0, np.asarray(q, float), t, np.eye(6) * 1e-4, 0.8, status)


def _frame(frame_id: int, grey: int = 0) -> MatchedFrame:
    return MatchedFrame(frame_id, 0, np.full((H, W, 3), grey, np.uint8), K)


def _outline_box(img: np.ndarray) -> tuple[float, float, int] | None:
    """(u centre, v centre, pixel count) of the orange outline pixels below the label rows."""
    m = (np.abs(img[..., 0].astype(int) - ORANGE[0]) < 20) & (np.abs(img[..., 1].astype(int) - ORANGE[1]) < 20) \
        & (img[..., 2] < 40)
    m[:36] = False  # the label (same colour) lives in the top-left corner
    v, u = np.nonzero(m)
    if len(u) == 0:
        return None
    return 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max()), len(u)


def _expected_box_centre(p: PoseEstimate) -> tuple[float, float]:
    verts, _ = MeshCache().get(OBJECT)
    uv = project_points(verts @ quaternion_to_matrix(p.quaternion_wxyz).T + p.translation_m, K)
    return 0.5 * (uv[:, 0].min() + uv[:, 0].max()), 0.5 * (uv[:, 1].min() + uv[:, 1].max())


# --------------------------------------------------------------------------------------------- pure parts


def test_matcher_releases_complete_frames_in_order_and_attaches_early_poses():
    m = FramePoseMatcher(keep_frames=4, max_lag_s=1.0)
    assert m.add_frame(_frame(0), 0.0) == []  # no track known yet: waits
    out = m.add_pose(_pose(0), 0.01)
    assert [f.frame_id for f in out] == [0] and set(out[0].poses) == {"t0"}
    assert m.add_pose(_pose(2), 0.02) == []  # early: frame 2 not here yet
    assert m.add_frame(_frame(1), 0.03) == []  # t0 is active and has no pose for 1: wait
    out = m.add_frame(_frame(2), 0.04)  # complete (early pose attached); releases 1 first, in order
    assert [(f.frame_id, set(f.poses)) for f in out] == [(1, set()), (2, {"t0"})]
    assert m.add_pose(_pose(1), 0.05) == [] and m.late_poses == 1


def test_matcher_waits_for_every_active_track_then_times_out():
    m = FramePoseMatcher(keep_frames=8, max_lag_s=0.5)
    m.add_frame(_frame(0), 0.0)
    m.add_pose(_pose(0, "a"), 0.0)
    m.add_pose(_pose(0, "b"), 0.0)
    m.add_frame(_frame(1), 0.1)
    assert m.add_pose(_pose(1, "a"), 0.1) == []  # b is still active and missing
    assert [f.frame_id for f in m.add_pose(_pose(1, "b"), 0.2)] == [1]
    m.add_frame(_frame(2), 0.3)
    assert m.poll(0.79) == []
    out = m.poll(0.81)  # waited max_lag_s: released without poses
    assert [f.frame_id for f in out] == [2] and out[0].poses == {}


def test_matcher_capacity_and_camera_restart():
    m = FramePoseMatcher(keep_frames=3, max_lag_s=10.0)
    released = []
    for i in range(5):
        released += m.add_frame(_frame(i), 0.0)
    assert [f.frame_id for f in released] == [0, 1] and m.buffered == 3
    m.add_frame(_frame(0), 0.0)  # ids went back: a restarted camera
    assert m.resets == 1 and m.buffered == 1
    assert [f.frame_id for f in m.flush()] == [0] and m.buffered == 0


def test_matcher_rejects_bad_settings():
    with pytest.raises(ViewInputError, match="keep_frames"):
        FramePoseMatcher(keep_frames=0)
    with pytest.raises(ViewInputError, match="max_lag_s"):
        FramePoseMatcher(max_lag_s=float("nan"))


def test_draw_poses_outline_at_pose_and_unknown_object_axes_only():
    meshes = MeshCache()
    p = _pose(0, x=0.05)
    img = draw_poses(np.zeros((H, W, 3), np.uint8), K, [p], meshes)
    box = _outline_box(img)
    assert box is not None and box[2] > 50
    assert np.allclose(box[:2], _expected_box_centre(p), atol=3.0)
    unknown = PoseEstimate("t9", "no_such_object", "cam0", 0, 0, np.array([1.0, 0, 0, 0]), np.array([0, 0, 0.6]),
                           np.eye(6), 0.5, "ok")
    with pytest.warns(RuntimeWarning, match="no_such_object"):
        img2 = draw_poses(np.zeros((H, W, 3), np.uint8), K, [unknown], meshes)
    assert img2[120:180, 140:200].any()  # the axes around the projected origin (160, 150)
    with pytest.raises(ViewInputError, match="uint8"):
        draw_poses(np.zeros((H, W), np.float32), K, [p], meshes)


def test_bad_arguments_are_refused_before_connecting(tmp_path):
    parser = argparse.ArgumentParser()
    view.add_arguments(parser)
    with pytest.raises(ViewInputError, match="--frames"):
        view.run(parser.parse_args(["--frames", "0", "--png-dir", str(tmp_path)]))
    with pytest.raises(ValueError, match="camera"):
        view.run(parser.parse_args(["--camera", "bad/id"]))
    if not view.rerun_available():
        with pytest.raises(ViewInputError, match="rerun"):
            view.run(parser.parse_args(["--rerun"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "a.mp4", "--png-dir", "b"])


# --------------------------------------------------------------------------------------------- on the bus


def _start_view(bus_env, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rbpose.services.cli", "view", "--quiet", *extra],
        env=dict(bus_env, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _summary(proc: subprocess.Popen, timeout: float = 60) -> dict:
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def test_view_png_stream_matches_poses_to_frames_by_id(tmp_path, endpoint, bus_env):
    """Frames of distinct grey levels from a real CameraClient; poses (moving in x) for even frame ids only, the
    pose of frame 4 sent before its frame. Each PNG must show the pose of its own frame id, or none."""
    from rbpose.client import CameraClient

    n = 10
    out = tmp_path / "png"
    with session(hub_config(endpoint)) as s:
        consumers = LivelinessWatcher(s, "consumer")
        proc = _start_view(bus_env, "--png-dir", str(out), "--frames", str(n), "--max-lag-ms", "400",
                           "--duration", "60")
        try:
            assert consumers.wait_for(1, 30), "the viewer did not come up"
            pub = data_publisher(s, keys.pose("t0"))
            poses = {i: _pose(i, x=-0.12 + 0.03 * i) for i in range(0, n, 2)}
            with CameraClient("cam0", session=s) as cam:
                wait_for_matching(cam, pub, what="the viewer's frame and pose subscriptions")
                for i in range(n):
                    if i == 4:
                        pub.put(poses[4].encode())  # early: before its frame
                    cam.publish(np.full((H, W, 3), 20 + 10 * i, np.uint8), K)
                    if i in poses and i != 4:
                        pub.put(poses[i].encode())
                    # lockstep: the next frame once the viewer has written this one (with its pose, or without
                    # one after --max-lag-ms)
                    png = out / f"cam0_{i:08d}.png"
                    wait_until(lambda png=png: png.exists() or proc.poll() is not None, 30,
                               what=f"the viewer's PNG of frame {i}")
            summary = _summary(proc)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert summary["frames_written"] == n and summary["poses_drawn"] == n // 2, summary
    files = sorted(out.glob("cam0_*.png"))
    assert [int(f.stem.split("_")[1]) for f in files] == list(range(n))
    for f in files:
        fid = int(f.stem.split("_")[1])
        img = cv2.imread(str(f))[:, :, ::-1]
        assert img[-1, -1, 0] == 20 + 10 * fid  # the right frame (its grey level)
        box = _outline_box(img)
        if fid in poses:
            assert box is not None, f"frame {fid}: no outline"
            assert np.allclose(box[:2], _expected_box_centre(poses[fid]), atol=3.0), (fid, box)
        else:
            assert box is None, f"frame {fid} has no pose but shows an outline at {box}"


def test_view_video_of_synthetic_camera_with_ground_truth_poses(tmp_path, endpoint, bus_env):
    """The real ``rbpose camera --source synthetic`` process; a pose per ground-truth message; an MP4 out."""
    n = 8
    video = tmp_path / "overlay.mp4"
    with session(hub_config(endpoint)) as s:
        gts = FifoSubscriber(s, keys.ground_truth("cam0"))
        consumers = LivelinessWatcher(s, "consumer")
        pub = data_publisher(s, keys.pose("gt-track"))
        viewer = _start_view(bus_env, "--out", str(video), "--frames", str(n), "--fps", "10", "--duration", "90")
        camera = None
        try:
            assert consumers.wait_for(1, 30), "the viewer did not come up"
            camera = subprocess.Popen(
                [sys.executable, "-m", "rbpose.services.cli", "camera", "--source", "synthetic", "--frames", str(n),
                 "--width", str(W), "--height", str(H), "--fps", "10", "--wait-roles", "consumer"],
                env=bus_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            )
            sent = 0
            end = time.monotonic() + 90
            while sent < n and time.monotonic() < end and viewer.poll() is None:
                item = gts.get(timeout=0.1)
                if item is None:
                    continue
                g = GroundTruth.decode(item[1])
                o = g.objects[0]
                pub.put(PoseEstimate("gt-track", o.object, "cam0", g.frame_id, g.stamp_ns, o.quaternion_wxyz,
                                     o.translation_m, np.eye(6) * 1e-4, 0.95, "ok").encode())
                sent += 1
            summary = _summary(viewer, 60)
            assert camera.wait(60) == 0, camera.stderr.read()[-2000:]
        finally:
            for p in (viewer, camera):
                if p is not None and p.poll() is None:
                    p.kill()
                    p.wait()
    assert sent == n
    assert summary["frames_written"] == n and summary["poses_drawn"] == n, summary
    path = Path(summary["output"])
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr)
    cap.release()
    assert len(frames) == n and frames[0].shape == (H, W, 3)


def test_view_stops_after_duration_with_nothing_published(tmp_path, bus_env):
    t0 = time.monotonic()
    summary = _summary(_start_view(bus_env, "--png-dir", str(tmp_path / "png"), "--duration", "1"), 60)
    assert summary["frames_written"] == 0 and summary["frames_received"] == 0
    assert time.monotonic() - t0 < 30
