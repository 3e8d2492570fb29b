"""Bad input on every key the services listen on, interleaved with valid traffic (issue 8): no service crashes,
every bad message is counted, and the valid track's output is exactly what it is without the garbage."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from busutil import hub_config, peer_config, wait_until
from conftest import free_port

from rbpose.client import CameraClient, TrackerClient
from rbpose.common.bus import session
from rbpose.filter_worker.service import FilterOptions, FilterWorker
from rbpose.gpu_worker.scorer import Scorer
from rbpose.gpu_worker.service import GpuWorker, WorkerOptions
from rbpose.proto import Frame, FrameInfo, keys
from tests.proto.factories import examples

N_FRAMES = 8


@pytest.fixture(scope="module")
def frames():
    from rbpose.scene.synth import SynthConfig, SyntheticScene

    scene = SyntheticScene(["006_mustard_bottle"], N_FRAMES, seed=9, config=SynthConfig(jpeg_quality=None))
    out = [scene.frame(i) for i in range(len(scene))]
    scene.close()
    return out


def _garbage(rng: np.random.Generator, i: int) -> bytes:
    """Random bytes, truncated or mutated valid messages of every kind, oversized payloads."""
    # Frames and frame notices of camera cam0 would be *valid* traffic on its keys: leave them out.
    ex = [m for m in examples().values() if not isinstance(m, Frame | FrameInfo)]
    kind = i % 4
    if kind == 0:
        return rng.integers(0, 256, int(rng.integers(0, 600)), dtype=np.uint8).tobytes()
    raw = bytearray(ex[i % len(ex)].encode())
    if kind == 1:
        return bytes(raw[: int(rng.integers(0, len(raw)))])
    if kind == 2:
        for _ in range(3):
            raw[int(rng.integers(0, len(raw)))] = int(rng.integers(0, 256))
        return bytes(raw)
    return ex[i % len(ex)].encode()  # a valid message of the wrong kind for the key


def _run(model, frames, fuzz: bool) -> tuple[list[tuple[int, str, np.ndarray, np.ndarray]], dict, dict]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with session(hub_config(ep)) as hub, session(peer_config(ep)) as g, session(peer_config(ep)) as f:
        gpu = GpuWorker(g, Scorer.from_model_folders([model]), WorkerOptions("gpu0"))
        # budget off: the two runs must give the same poses bit for bit, whatever the round trips took
        filt = FilterWorker(f, FilterOptions("filter0", reply_timeout_ms=5000, seed=1, budget_fraction=None))
        threads = [threading.Thread(target=w.run, args=(stop,), daemon=True) for w in (gpu, filt)]
        for t in threads:
            t.start()
        out = []
        rng = np.random.default_rng(0)
        with TrackerClient(session=hub) as client, CameraClient("cam0", session=hub) as cam:
            client.wait_ready(20)
            client.start("valid", "006_mustard_bottle", "cam0", pose=frames[0].objects[0].T_cam_obj)
            assert wait_until(lambda: "valid" in filt.tracks, 10)
            pubs = {k: hub.declare_publisher(k) for k in (keys.frame("cam0"), keys.frame_info("cam0"),
                                                           keys.frame("camX"), keys.track_command("valid"),
                                                           keys.track_command("fuzz"))}
            cam.wait_for_subscribers(10)
            with client.poses(track="valid") as poses:
                n_bad = 0
                for i, fr in enumerate(frames):
                    if fuzz:  # garbage on every key, between the valid frames
                        for j in range(80):
                            for key, pub in pubs.items():
                                payload = _garbage(rng, n_bad)
                                if key.endswith("/frame") and j % 20 == 0:
                                    payload = b"\x00" * (Frame.MAX_BYTES + 1)  # oversized
                                pub.put(payload)
                                n_bad += 1
                            if j % 4 == 0:
                                for _ in hub.get(keys.score("gpu0"), payload=_garbage(rng, n_bad), timeout=2):
                                    pass
                                n_bad += 1
                    cam.publish(fr.rgb, fr.K, stamp_ns=int(1e9 + i * 1e9 / 30), frame_id=i)
                    p = None
                    end = time.monotonic() + 30
                    while time.monotonic() < end:
                        p = poses.get(0.1)
                        if p is not None and p.frame_id == i:
                            break
                    assert p is not None and p.frame_id == i, f"no pose for frame {i}"
                    out.append((p.frame_id, p.status, p.quaternion_wxyz, p.translation_m))
            assert all(t.is_alive() for t in threads), "a service died"
            gpu_bad, filt_bad = dict(gpu.bad.counts), dict(filt.bad.counts)
        stop.set()
        for t in threads:
            t.join(10)
    return out, gpu_bad, filt_bad


def test_garbage_is_counted_and_changes_nothing(mustard_model, frames, monkeypatch):
    monkeypatch.setenv("RBPOSE_MODELS", str(mustard_model.parent))
    clean, gb0, fb0 = _run(mustard_model, frames, fuzz=False)
    fuzzed, gpu_bad, filt_bad = _run(mustard_model, frames, fuzz=True)
    assert gb0 == {} and fb0 == {}
    assert gpu_bad.get("frame", 0) > 500 and gpu_bad.get("score_request", 0) > 100, gpu_bad
    assert filt_bad.get("frame_info", 0) > 300 and filt_bad.get("track_command", 0) > 500, filt_bad
    assert len(clean) == len(fuzzed) == N_FRAMES
    for (fa, sa, qa, ta), (fb, sb, qb, tb) in zip(clean, fuzzed, strict=True):
        assert fa == fb and sa == sb
        assert np.array_equal(qa, qb) and np.array_equal(ta, tb), f"frame {fa}: output changed by garbage"
