"""rbpose.client against the real services: a GPU worker and a filter worker in this process, on loopback,
tracking a rendered clip; every consumption style (iterator, callback, asyncio) at once."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest
from busutil import hub_config, peer_config, wait_until
from live_stack import free_port, live_stack, models_env, render_clip

from rbpose.client import CameraClient, NotReachableError, PoseEstimate, TrackerClient
from rbpose.common.bus import session
from rbpose.proto.messages import TRACK_STATUSES

OBJECT = "006_mustard_bottle"


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return render_clip(tmp_path_factory.mktemp("clip") / "mustard.mp4", [OBJECT], n_frames=30)


@pytest.fixture(scope="module")
def stack(mustard_model, tmp_path_factory):
    with models_env([mustard_model], tmp_path_factory.mktemp("models")), live_stack([mustard_model]) as st:
        yield st


def test_track_a_clip_with_iterator_callback_and_asyncio(stack, clip):
    T0 = clip.T0[OBJECT]
    by_callback: list[PoseEstimate] = []
    by_async: list[PoseEstimate] = []
    with TrackerClient(stack.conf) as client, CameraClient("camT", stack.conf) as cam:
        client.wait_ready(10)
        assert client.workers() == ["gpu0"] and client.filters() == ["filter0"]
        poses = client.poses(track="track1")
        client.on_pose(by_callback.append, object=OBJECT)
        async_sub = client.poses(camera="camT")
        loop = asyncio.new_event_loop()

        async def consume() -> None:
            async for est in async_sub:
                by_async.append(est)

        consumer = threading.Thread(target=lambda: loop.run_until_complete(consume()), daemon=True)
        consumer.start()
        client.start("track1", OBJECT, "camT", pose=T0, image_size=(640, 480))
        hosted = client.wait_track("track1", timeout=10)
        assert hosted["filter"] == "filter0" and hosted["object"] == OBJECT and hosted["camera"] == "camT"
        assert cam.wait_for_subscribers(10) and cam.has_subscribers
        got: list[PoseEstimate] = []
        for i, rgb in enumerate(clip.frames):
            fid = cam.publish(rgb, clip.K, stamp_ns=1_000_000_000 + round(i * 1e9 / clip.fps))
            # lockstep: the next frame once this one's pose is in (30 s at most; the asserts below judge)
            end = time.monotonic() + 30
            while (not got or got[-1].frame_id < fid) and time.monotonic() < end:
                if (est := poses.get(timeout=0.5)) is not None:
                    got.append(est)
        client.stop("track1")
        assert wait_until(lambda: client.tracks() == [], 5), client.tracks()
        async_sub.close()
        consumer.join(5)
        assert not consumer.is_alive(), "the async iterator did not end on close()"
        loop.close()

    assert len(got) >= 8, f"only {len(got)} poses for {len(clip.frames)} frames"
    ids = [p.frame_id for p in got]
    assert ids == sorted(ids) and len(set(ids)) == len(ids), "poses follow frame order, once each"
    first = got[0]
    assert (first.track, first.object, first.camera) == ("track1", OBJECT, "camT")
    assert first.stamp_ns == 1_000_000_000 + round(first.frame_id * 1e9 / clip.fps), "the capture stamp is kept"
    for p in got:
        T = p.matrix()
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        assert np.allclose(T[:3, 3], p.translation_m) and abs(np.linalg.norm(p.quaternion_wxyz) - 1) < 1e-6
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert p.covariance.shape == (6, 6) and np.allclose(p.covariance, p.covariance.T)
        assert p.status in TRACK_STATUSES and -1.001 <= p.confidence <= 1.001
    # Started from the true pose: the first estimate is near it (plumbing, not accuracy: the model may be tiny).
    assert np.linalg.norm(got[0].translation_m - clip.T0[OBJECT][:3, 3]) < 0.15
    assert {p.frame_id for p in got} <= {p.frame_id for p in by_callback}, "the callback saw every estimate"
    assert {p.frame_id for p in got} <= {p.frame_id for p in by_async}, "the async iterator saw every estimate"
    assert stack.filter.bad.total == 0 and stack.gpu.bad.total == 0


def test_wait_track_reports_a_refused_start(stack):
    with TrackerClient(stack.conf) as client:
        client.wait_ready(10)
        client.start("nomodel", "002_master_chef_can", "camT")  # no model folder for it: the filter refuses
        with pytest.raises(NotReachableError, match="not hosted by any filter.*refused"):
            client.wait_track("nomodel", timeout=1.0)
    assert wait_until(lambda: stack.filter.bad.counts.get("track_command", 0) >= 1, 5)
    stack.filter.bad.counts.clear()


def test_has_subscribers_and_wait_ready_follow_the_gpu_worker(stack):
    """A fresh network: no GPU worker, then one (sharing the loaded scorer), then none again."""
    from rbpose.gpu_worker.service import GpuWorker, WorkerOptions

    ep = f"tcp/127.0.0.1:{free_port()}"
    with session(hub_config(ep)) as hub, CameraClient("camS", session=hub) as cam, TrackerClient(session=hub) as tc:
        assert cam.has_subscribers is False  # no GPU worker (the tracker client on this session is none)
        assert cam.wait_for_subscribers(0.2) is False
        stop = threading.Event()
        with session(peer_config(ep)) as g:
            worker = GpuWorker(g, stack.scorer, WorkerOptions("gpuS"))
            t = threading.Thread(target=worker.run, args=(stop,), daemon=True)
            t.start()
            assert cam.wait_for_subscribers(10) and cam.has_subscribers is True
            assert wait_until(lambda: tc.workers() == ["gpuS"], 10)
            with pytest.raises(NotReachableError) as err:
                tc.wait_ready(timeout=0.3)
            assert "no filter worker reachable" in str(err.value) and "GPU worker" not in str(err.value)
            stop.set()
            t.join(10)
        assert wait_until(lambda: not cam.has_subscribers, 10), "has_subscribers stays True after the worker left"
        assert wait_until(lambda: tc.workers() == [], 10)
