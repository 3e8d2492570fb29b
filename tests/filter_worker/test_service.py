"""The filter worker service with a real GPU worker, real rendered frames and real Zenoh sessions."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from busutil import hub_config, peer_config, wait_until
from conftest import free_port

from rbpose.client import CameraClient, TrackerClient
from rbpose.common.bus import session
from rbpose.filter_worker.service import FilterOptions, FilterWorker, owner_of
from rbpose.gpu_worker.scorer import Scorer
from rbpose.gpu_worker.service import GpuWorker, WorkerOptions
from rbpose.proto import TrackCommand, keys


@pytest.fixture(scope="module")
def frames():
    from rbpose.scene.synth import SynthConfig, SyntheticScene

    scene = SyntheticScene(["006_mustard_bottle"], 40, seed=3, config=SynthConfig(jpeg_quality=None))
    out = [scene.frame(i) for i in range(len(scene))]
    scene.close()
    return out


@pytest.fixture
def services(mustard_model, monkeypatch):
    monkeypatch.setenv("RBPOSE_MODELS", str(mustard_model.parent))
    ep = f"tcp/127.0.0.1:{free_port()}"
    gpu_stop, filt_stop = threading.Event(), threading.Event()
    with session(hub_config(ep)) as hub, session(peer_config(ep)) as g, session(peer_config(ep)) as f:
        gpu = GpuWorker(g, Scorer.from_model_folders([mustard_model]), WorkerOptions("gpu0"))
        filt = FilterWorker(f, FilterOptions("filter0", reply_timeout_ms=500, seed=0))
        threads = [
            threading.Thread(target=gpu.run, args=(gpu_stop,), daemon=True),
            threading.Thread(target=filt.run, args=(filt_stop,), daemon=True),
        ]
        for t in threads:
            t.start()
        with TrackerClient(session=hub) as client:
            client.wait_ready(20)
            yield hub, client, gpu, filt, gpu_stop
        gpu_stop.set()
        filt_stop.set()
        for t in threads:
            t.join(10)


def _drain(poses, into: list, n: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while len(into) < n and time.monotonic() < end:
        p = poses.get(0.05)
        if p is not None:
            into.append(p)
    return len(into) >= n


def test_owner_is_stable_and_spreads_tracks():
    live = ["f1", "f0", "f2"]
    owners = [owner_of(f"track{i}", live) for i in range(60)]
    assert owners == [owner_of(f"track{i}", sorted(live)) for i in range(60)]
    assert set(owners) == set(live)
    assert owner_of("x", []) is None


def test_track_publishes_poses_then_goes_stale_without_worker(services, frames):
    hub, client, gpu, filt, gpu_stop = services
    T0 = frames[0].objects[0].T_cam_obj
    got: list = []
    with CameraClient("cam0", session=hub) as cam, client.poses(track="t1") as poses:
        client.start("t1", "006_mustard_bottle", "cam0", pose=T0)
        assert wait_until(lambda: "t1" in filt.tracks, 10)
        assert cam.wait_for_subscribers(10)
        for f in frames[:25]:
            cam.publish(f.rgb, f.K)
            time.sleep(1 / 15)
        assert _drain(poses, got, 10, 20), len(got)
        ids = [p.frame_id for p in got]
        assert ids == sorted(ids) and len(set(ids)) == len(ids), "poses must follow frame order, once each"
        ok = [p for p in got if p.status == "ok"]
        assert ok, [p.status for p in got]
        assert "total" in ok[-1].latency_ms and "score_roundtrip" in ok[-1].latency_ms
        assert 0 <= ok[-1].latency_ms["frame_in"] <= ok[-1].latency_ms["total"]
        assert np.allclose(ok[-1].covariance, ok[-1].covariance.T)
        listed = client.tracks()
        assert [t["track"] for t in listed] == ["t1"] and listed[0]["filter"] == "filter0"
        # The GPU worker goes away: the filter keeps publishing predicted poses marked stale.
        gpu_stop.set()
        assert wait_until(lambda: client.workers() == [], 10)
        time.sleep(0.3)
        while poses.get(0.05) is not None:
            pass
        got.clear()
        for f in frames[25:40]:
            cam.publish(f.rgb, f.K)
            time.sleep(1 / 15)
        assert _drain(poses, got, 5, 10), len(got)
        assert {p.status for p in got} <= {"stale", "lost"}, [p.status for p in got]
    client.stop("t1")
    assert wait_until(lambda: "t1" not in filt.tracks, 5)


def test_bad_commands_are_refused_and_counted(services):
    hub, client, _, filt, _ = services
    pub = hub.declare_publisher(keys.track_command("bad"))
    time.sleep(0.3)
    pub.put(b"\x00garbage")
    pub.put(TrackCommand("start", "bad", "no_such_object", "cam0").encode())
    assert wait_until(lambda: filt.bad.counts.get("track_command", 0) >= 2, 5), filt.bad.counts
    assert "bad" not in filt.known


def test_re_announced_command_does_not_reset_a_running_track(services, frames):
    hub, client, _, filt, _ = services
    with CameraClient("cam1", session=hub) as cam:
        client.start("t2", "006_mustard_bottle", "cam1", pose=frames[0].objects[0].T_cam_obj)
        assert wait_until(lambda: "t2" in filt.tracks, 10)
        assert cam.wait_for_subscribers(10)
        for f in frames[:5]:
            cam.publish(f.rgb, f.K)
            time.sleep(0.1)
        assert wait_until(lambda: filt.tracks["t2"].tracker is not None, 10)
        tracker = filt.tracks["t2"].tracker
        payload = client._active["t2"]  # what the client re-announces when a filter joins
        hub.put(keys.track_command("t2"), payload)
        time.sleep(0.5)
        assert filt.tracks["t2"].tracker is tracker, "an identical re-announcement must not re-initialise"
        client.reset("t2", "006_mustard_bottle", "cam1", pose=frames[4].objects[0].T_cam_obj)
        assert wait_until(lambda: filt.tracks.get("t2") is not None and filt.tracks["t2"].tracker is not tracker, 5)


def test_duplicate_old_and_skipped_frames(services, frames):
    """Duplicated and out-of-order frame ids are ignored and counted; a gap (camera stall, dropped frames)
    scales the motion noise by the real interval instead of breaking the track."""
    hub, client, _, filt, _ = services
    with CameraClient("cam2", session=hub) as cam, client.poses(track="t3") as poses:
        client.start("t3", "006_mustard_bottle", "cam2", pose=frames[0].objects[0].T_cam_obj)
        assert wait_until(lambda: "t3" in filt.tracks, 10)
        assert cam.wait_for_subscribers(10)
        time.sleep(0.3)
        t0 = 1_000_000_000
        seen: list[int] = []
        # ids 0, 1, 2, then 2 again (duplicate), 1 (out of order), then a 1 s stall and id 33 (frames dropped)
        for fid, idx, stamp_s in ((0, 0, 0.0), (1, 1, 1 / 30), (2, 2, 2 / 30), (2, 2, 2 / 30), (1, 1, 1 / 30),
                                  (33, 5, 1.1)):
            cam.publish(frames[idx].rgb, frames[idx].K, frame_id=fid, stamp_ns=t0 + int(stamp_s * 1e9))
            end = time.monotonic() + 10
            while time.monotonic() < end:  # wait for this frame's pose (or give up quickly for ignored ones)
                p = poses.get(0.1)
                if p is not None:
                    seen.append(p.frame_id)
                if (seen and seen[-1] == fid) or (fid in seen[:-1]) or (fid < max(seen, default=-1)):
                    break
        time.sleep(0.5)
        while (p := poses.get(0.05)) is not None:
            seen.append(p.frame_id)
        counters = filt.tracks["t3"].counters
    assert seen == sorted(set(seen)), seen  # one pose per frame id, in order
    assert 33 in seen and seen.count(2) == 1
    assert counters.get("duplicate_frames", 0) + counters.get("old_frames", 0) >= 2, counters
