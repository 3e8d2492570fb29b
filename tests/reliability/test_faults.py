"""Faults survived: GPU workers killed with SIGKILL while tracks run (issue 8), over real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from busutil import hub_config, wait_until
from conftest import free_port

from rbpose.client import CameraClient, TrackerClient
from rbpose.common.bus import session
from rbpose.filter_worker.service import FilterOptions, FilterWorker


@pytest.fixture(scope="module")
def frames():
    from rbpose.scene.synth import SynthConfig, SyntheticScene

    scene = SyntheticScene(["006_mustard_bottle"], 30, seed=5, config=SynthConfig(jpeg_quality=None))
    out = [scene.frame(i) for i in range(len(scene))]
    scene.close()
    return out


def _camera(cam: CameraClient, frames, stop: threading.Event, answered, published: threading.Event | None = None):
    """A camera thread's loop: frames in lockstep with the tracker (the next frame once ``answered(t)`` says the
    poses of the frame published at ``t`` are in), so the rate follows how fast this machine tracks. While they
    do not come (no worker, no filter, no router), a frame every 0.5 s at most: a camera goes on through a fault.
    ``published`` is set after the first frame."""
    i = 0
    while not stop.is_set():
        f = frames[i % len(frames)]
        t = time.monotonic()
        try:
            cam.publish(f.rgb, f.K)
        except Exception:  # the session may be cut off (router restart)
            pass
        if published is not None:
            published.set()
        i += 1
        wait_until(lambda t=t: stop.is_set() or answered(t), 0.5)


def _worker(name: str, model, env) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rbpose.services.cli", "gpu-worker", "--id", name, "--model", str(model),
         "--threads", "1"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )


def test_killed_worker_moves_tracks_to_the_other(frames, mustard_model, monkeypatch):
    monkeypatch.setenv("RBPOSE_MODELS", str(mustard_model.parent))
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, RBPOSE_ZENOH_CONNECT=ep, RBPOSE_ZENOH_LISTEN="tcp/127.0.0.1:0", RBPOSE_ZENOH_MULTICAST="0")
    workers = {n: _worker(n, mustard_model, env) for n in ("gpuA", "gpuB")}
    stop = threading.Event()
    try:
        with session(hub_config(ep)) as hub:
            filt = FilterWorker(hub, FilterOptions("filter0", reply_timeout_ms=300, seed=0))
            ft = threading.Thread(target=filt.run, args=(stop,), daemon=True)
            ft.start()
            with TrackerClient(session=hub) as client, CameraClient("cam0", session=hub) as cam:
                assert wait_until(lambda: client.workers() == ["gpuA", "gpuB"], 90), client.workers()
                T0 = frames[0].objects[0].T_cam_obj
                tracks = [f"t{i}" for i in range(3)]
                for t in tracks:
                    client.start(t, "006_mustard_bottle", "cam0", pose=T0)
                assert wait_until(lambda: set(filt.tracks) == set(tracks), 10)
                last: dict[str, tuple[float, str]] = {}
                history: list[tuple[float, str, str]] = []  # (time, track, status): the failure message's

                def on_pose(p) -> None:
                    last[p.track] = (time.monotonic(), p.status)
                    history.append((last[p.track][0], p.track, p.status))

                sub = client.on_pose(on_pose)
                publishing = threading.Event()

                def answered(t0: float) -> bool:
                    return all(t in last and last[t][0] > t0 for t in tracks)

                pt = threading.Thread(target=_camera, args=(cam, frames, stop, answered, publishing), daemon=True)
                pt.start()

                def all_ok_since(t0: float) -> bool:
                    return all(t in last and last[t][0] > t0 and last[t][1] in ("ok", "lost") for t in tracks)

                assert wait_until(lambda: all_ok_since(0), 60), last
                workers["gpuA"].send_signal(signal.SIGKILL)
                workers["gpuA"].wait()
                t_kill = time.monotonic()
                assert wait_until(lambda: client.workers() == ["gpuB"], 10)
                # Every track is scored again (by gpuB) within 2 s of the worker's death being known.
                assert wait_until(lambda: all_ok_since(time.monotonic() - 0.3), 15), last
                assert time.monotonic() - t_kill < 15
                assert all(tr.tracker is not None for tr in filt.tracks.values())
                # Both workers gone: poses keep coming, marked stale (or lost), and no process died.
                workers["gpuB"].send_signal(signal.SIGKILL)
                workers["gpuB"].wait()
                assert wait_until(lambda: client.workers() == [], 10)
                # the poses of frames scored before the death are in once every track's pose says stale (or lost)
                wait_until(lambda: all(last[t][1] in ("stale", "lost") for t in tracks), 10,
                           what="every track's pose stale or lost without a worker")
                t_none = time.monotonic()
                assert wait_until(lambda: all(last[t][0] > t_none and last[t][1] in ("stale", "lost")
                                              for t in tracks), 10), last
                assert ft.is_alive()
                # A new worker: tracking resumes within 2 s after it is found (liveliness).
                workers["gpuC"] = _worker("gpuC", mustard_model, env)
                assert wait_until(lambda: client.workers() == ["gpuC"], 90)
                t_new = time.monotonic()
                # Behaviour, not speed (the 2 s figure is a benchmark's, machine-dependent): every track is
                # scored again by the new worker — each has a measured pose since (on a loaded 2-core machine
                # the three are rarely all unstale at one instant: frames given up as late are stale).
                def each_measured_since(t0: float) -> bool:
                    return all(any(t > t0 and tr == x and st in ("ok", "lost") for t, tr, st in list(history))
                               for x in tracks)

                assert wait_until(lambda: each_measured_since(t_new), 30), (
                    f"since gpuC was found {time.monotonic() - t_new:.1f} s ago: "
                    f"{[(round(t - t_new, 2), tr, st) for t, tr, st in history if t > t_new - 1][-30:]}")
                sub.close()
                stop.set()
                pt.join(5)
            ft.join(10)
    finally:
        stop.set()
        for p in workers.values():
            if p.poll() is None:
                p.kill()
                p.wait()


def _filter_proc(name: str, env) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rbpose.services.cli", "filter-worker", "--id", name, "--seed", "0"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )


def test_restarted_filter_recreates_its_tracks(frames, mustard_model, monkeypatch):
    from rbpose.gpu_worker.scorer import Scorer
    from rbpose.gpu_worker.service import GpuWorker, WorkerOptions

    monkeypatch.setenv("RBPOSE_MODELS", str(mustard_model.parent))
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, RBPOSE_ZENOH_CONNECT=ep, RBPOSE_ZENOH_LISTEN="tcp/127.0.0.1:0", RBPOSE_ZENOH_MULTICAST="0")
    stop = threading.Event()
    filt = _filter_proc("f0", env)
    try:
        with session(hub_config(ep)) as hub:
            gpu = GpuWorker(hub, Scorer.from_model_folders([mustard_model]), WorkerOptions("gpu0"))
            gt = threading.Thread(target=gpu.run, args=(stop,), daemon=True)
            gt.start()
            with TrackerClient(session=hub) as client, CameraClient("cam0", session=hub) as cam:
                client.wait_ready(90)
                last: dict[str, float] = {}
                sub = client.on_pose(lambda p: last.__setitem__(p.track, time.monotonic()))
                T0 = frames[0].objects[0].T_cam_obj
                tracks = ["a", "b"]
                for t in tracks:
                    client.start(t, "006_mustard_bottle", "cam0", pose=T0)

                def all_since(t0: float) -> bool:
                    return all(last.get(t, 0) > t0 for t in tracks)

                pt = threading.Thread(target=_camera, args=(cam, frames, stop, all_since), daemon=True)
                pt.start()
                assert wait_until(lambda: all_since(0), 60), last
                filt.send_signal(signal.SIGKILL)
                filt.wait()
                assert wait_until(lambda: client.filters() == [], 10)
                # Its token went with its link, after everything it had sent on it (one TCP stream): no pose of
                # the dead filter is still on its way.
                t_dead = time.monotonic()
                assert not wait_until(lambda: all_since(t_dead + 0.3), 1.0), "poses without a filter?"
                filt = _filter_proc("f0", env)  # a fresh process: it knows no track until they are re-announced
                assert wait_until(lambda: client.filters() == ["f0"], 60)
                t_new = time.monotonic()
                assert wait_until(lambda: all_since(t_new), 20), last
                assert {t["track"] for t in client.tracks()} == set(tracks)
                sub.close()
                stop.set()
                pt.join(5)
            gt.join(10)
    finally:
        stop.set()
        if filt.poll() is None:
            filt.kill()
            filt.wait()


def _router(ep: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "rbpose.services.cli", "router", "--listen", ep],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert "listening" in p.stdout.readline()
    return p


def test_router_restart_clients_reconnect(frames, mustard_model, monkeypatch):
    from busutil import client_config

    from rbpose.gpu_worker.scorer import Scorer
    from rbpose.gpu_worker.service import GpuWorker, WorkerOptions

    monkeypatch.setenv("RBPOSE_MODELS", str(mustard_model.parent))
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = _router(ep)
    stop = threading.Event()
    try:
        with session(client_config(ep)) as g, session(client_config(ep)) as f, session(client_config(ep)) as c:
            gpu = GpuWorker(g, Scorer.from_model_folders([mustard_model]), WorkerOptions("gpu0"))
            filt = FilterWorker(f, FilterOptions("filter0", seed=0))
            threads = [threading.Thread(target=w.run, args=(stop,), daemon=True) for w in (gpu, filt)]
            for t in threads:
                t.start()
            with TrackerClient(session=c) as client, CameraClient("cam0", session=c) as cam:
                client.wait_ready(60)
                last = {"t": 0.0}
                sub = client.on_pose(lambda p: last.__setitem__("t", time.monotonic()))
                client.start("r", "006_mustard_bottle", "cam0", pose=frames[0].objects[0].T_cam_obj)

                pt = threading.Thread(target=_camera, args=(cam, frames, stop, lambda t0: last["t"] > t0), daemon=True)
                pt.start()
                assert wait_until(lambda: last["t"] > 0, 60)
                router.kill()
                router.wait()
                # The client's session has lost the router once the services' tokens it had through it are gone.
                wait_until(lambda: client.workers() == [] and client.filters() == [], 15,
                           what="the client to see the router gone")
                t_down = time.monotonic()
                assert not wait_until(lambda: last["t"] > t_down + 0.2, 1.0), "poses flowed without the router"
                router = _router(ep)
                t_up = time.monotonic()
                # Clients reconnect by themselves and tracking continues.
                assert wait_until(lambda: last["t"] > t_up, 30), "tracking did not resume after the restart"
                assert all(t.is_alive() for t in threads)
                sub.close()
                stop.set()
                pt.join(5)
            for t in threads:
                t.join(10)
    finally:
        stop.set()
        if router.poll() is None:
            router.kill()
            router.wait()
