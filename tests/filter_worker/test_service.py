"""The filter worker service with a real GPU worker, real rendered frames and real Zenoh sessions: a smoke test
of the loop around the scheduler. What the filter decides (latest wins, timeouts, failover, duplicate frames,
commands, ownership, search) is tested deterministically with a fake clock in ``test_scheduler.py``."""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
from busutil import hub_config, peer_config, wait_until
from conftest import free_port

from rbpose.client import CameraClient, TrackerClient
from rbpose.common.bus import session
from rbpose.filter_worker.service import FilterOptions, FilterWorker
from rbpose.gpu_worker.scorer import Scorer
from rbpose.gpu_worker.service import GpuWorker, WorkerOptions


@pytest.fixture(scope="module")
def frames():
    from rbpose.scene.synth import SynthConfig, SyntheticScene

    scene = SyntheticScene(["006_mustard_bottle"], 40, seed=3, config=SynthConfig(jpeg_quality=None))
    out = [scene.frame(i) for i in range(len(scene))]
    scene.close()
    return out


@contextmanager
def _running(mustard_model, monkeypatch, **options):
    monkeypatch.setenv("RBPOSE_MODELS", str(mustard_model.parent))
    ep = f"tcp/127.0.0.1:{free_port()}"
    gpu_stop, filt_stop = threading.Event(), threading.Event()
    with session(hub_config(ep)) as hub, session(peer_config(ep)) as g, session(peer_config(ep)) as f:
        gpu = GpuWorker(g, Scorer.from_model_folders([mustard_model]), WorkerOptions("gpu0"))
        # the compute budget off unless a test asks: what these tests check must not depend on the machine's speed
        options.setdefault("budget_fraction", None)
        filt = FilterWorker(f, FilterOptions("filter0", reply_timeout_ms=500, seed=0, **options))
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


@pytest.fixture
def services(mustard_model, monkeypatch):
    with _running(mustard_model, monkeypatch) as running:
        yield running


def _drain(poses, into: list, n: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while len(into) < n and time.monotonic() < end:
        p = poses.get(0.05)
        if p is not None:
            into.append(p)
    return len(into) >= n


@contextmanager
def _tracking(hub, client, filt, frames):
    """Track t1 of the mustard bottle on cam0 from its first pose: (camera, pose subscription)."""
    with CameraClient("cam0", session=hub) as cam, client.poses(track="t1") as poses:
        client.start("t1", "006_mustard_bottle", "cam0", pose=frames[0].objects[0].T_cam_obj)
        assert wait_until(lambda: "t1" in filt.tracks, 10)
        assert cam.wait_for_subscribers(10)
        yield cam, poses


def test_track_publishes_poses_then_goes_stale_without_worker(services, frames):
    hub, client, gpu, filt, gpu_stop = services
    got: list = []
    with _tracking(hub, client, filt, frames) as (cam, poses):
        # Paced by the poses (each frame once the previous one's pose is out), so that the count does not depend
        # on how fast this machine scores.
        for i, f in enumerate(frames[:12]):
            cam.publish(f.rgb, f.K)
            assert _drain(poses, got, i + 1, 30), (i, len(got))
        assert len(got) >= 10, len(got)
        ids = [p.frame_id for p in got]
        assert ids == sorted(ids) and len(set(ids)) == len(ids), "poses must follow frame order, once each"
        ok = [p for p in got if p.status == "ok"]
        assert ok, [(p.status, round(p.confidence, 3)) for p in got]
        assert "total" in ok[-1].latency_ms and "score_roundtrip" in ok[-1].latency_ms
        assert 0 <= ok[-1].latency_ms["frame_in"] <= ok[-1].latency_ms["total"]
        assert np.allclose(ok[-1].covariance, ok[-1].covariance.T)
        listed = client.tracks()
        assert [t["track"] for t in listed] == ["t1"] and listed[0]["filter"] == "filter0"
        # The GPU worker goes away: the filter keeps publishing predicted poses marked stale.
        gpu_stop.set()
        assert wait_until(lambda: client.workers() == [], 10)
        while poses.get(0.05) is not None:  # (every frame above has had its pose: nothing should be left)
            pass
        got.clear()
        # Paced by the poses again, until 5 have come (a frame the filter gives no pose for is not waited on).
        for f in frames[25:40]:
            cam.publish(f.rgb, f.K)
            _drain(poses, got, len(got) + 1, 10)
            if len(got) >= 5:
                break
        assert _drain(poses, got, 5, 10), len(got)
        assert {p.status for p in got} <= {"stale", "lost"}, [p.status for p in got]
    client.stop("t1")
    assert wait_until(lambda: "t1" not in filt.tracks, 5)


def test_two_requests_in_flight_track_every_frame_of_a_pair(mustard_model, monkeypatch, frames):
    """--in-flight 2 through the real services: frames published two at a time, the second as soon as the filter
    would send it as a second request (the first out as long as the worker takes) or the first reply is in;
    every frame gets its pose, in order, once, and the track follows the object."""
    with _running(mustard_model, monkeypatch, max_in_flight=2) as (hub, client, gpu, filt, _):
        got: list = []
        with _tracking(hub, client, filt, frames) as (cam, poses):
            cam.publish(frames[0].rgb, frames[0].K)  # the first reply tells the filter the worker's time
            assert _drain(poses, got, 1, 30)
            for i in range(1, 15, 2):  # a pair: the second once a second request may go or the reply is in
                sent, replied = filt.counters["requests"], filt.counters["replies"]
                cam.publish(frames[i].rgb, frames[i].K)
                wait_until(lambda sent=sent: filt.counters["requests"] > sent, 30, step=0.001,
                           what=f"the request for frame {i}")
                wait_until(lambda r=replied: filt.scheduler.second_request_open("t1") or filt.counters["replies"] > r,
                           30, step=0.001, what="a second request open, or the reply")
                cam.publish(frames[i + 1].rgb, frames[i + 1].K)
                assert _drain(poses, got, i + 2, 30), (i, len(got))
            cam.publish(frames[15].rgb, frames[15].K)
            assert _drain(poses, got, 16, 30)
        ids = [p.frame_id for p in got]
        assert ids == sorted(ids) and len(set(ids)) == len(ids) == 16
        # On loopback the worker's time is nearly the whole round trip, so a second request rarely goes (there is
        # no link to overlap; the scheduler's tests show when it does): every frame must get its pose either way.
        tracker = filt.tracks["t1"].tracker
        assert tracker.counters["missed_replies"] == 0, tracker.counters
        statuses = [p.status for p in got]
        # Not lost, and `ok` while its similarity holds its level: on this 16-frame scene 5-16 poses were `ok`
        # (the relative rule and the refinement's disagreement make frames `stale`; measured on the hard scenes)
        assert "lost" not in statuses and statuses.count("ok") >= 4, statuses
        # Followed, not lost: on this scene one and two in flight alike end 1.6-5.2 cm off after 15 frames (three
        # probe runs each; a fresh-clone CI run ended 9.3 cm off, mostly depth); 15 cm is 0.75 of the bottle's
        # diameter. (The last pose may be `stale` under the relative rule.) Precision: the hard-scene benchmark.
        T = frames[15].objects[0].T_cam_obj
        assert np.linalg.norm(got[-1].translation_m - T[:3, 3]) < 0.15
