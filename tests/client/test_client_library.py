"""rbpose.client without the services: import hygiene, input checks, pose subscriptions over real Zenoh.

Poses are published here by a second real session exactly as a filter worker would (same keys, same codec),
so that malformed payloads, filters and the three consumption styles can be checked deterministically.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from busutil import hub_config, peer_config, wait_until
from live_stack import REPO, free_port

from rbpose.client import CameraClient, NotReachableError, PoseEstimate, TrackerClient, check_intrinsics
from rbpose.common.bus import session
from rbpose.proto import Frame, TrackCommand, keys

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


def estimate(track: str = "t1", obj: str = "006_mustard_bottle", camera: str = "cam0", frame_id: int = 0,
             **overrides) -> PoseEstimate:
    """A valid estimate (identity rotation 0.7 m ahead), with fields replaced by ``overrides``."""
    fields = dict(
        track=track, object=obj, camera=camera, frame_id=frame_id, stamp_ns=1_000 + frame_id,
        quaternion_wxyz=np.array([1.0, 0, 0, 0]), translation_m=np.array([0.01, -0.02, 0.7]),
        covariance=np.diag([1e-4, 1e-4, 4e-4, 1e-2, 1e-2, 1e-2]), confidence=0.8, status="ok",
    )
    fields.update(overrides)
    return PoseEstimate(**fields)


@pytest.fixture
def bus():
    """``(hub session, publisher session, client config)`` on a fresh loopback endpoint."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with session(hub_config(ep)) as hub, session(peer_config(ep)) as pub:
        yield hub, pub, peer_config(ep)


def _publisher(s, track: str):
    return s.declare_publisher(keys.pose(track))


def _wait_matched(pub, timeout: float = 5.0) -> None:
    assert wait_until(lambda: pub.matching_status.matching, timeout), "the subscription never matched"


# An end marker, published last by the same session (same priority, one link, so in order). Each subscription
# is served by a thread of its own, so one that has the marker says nothing of another: a test waits on each
# subscription's own count of arrivals (``arrived``) before it reads what that subscription kept.
END = estimate("end", "obj_end", "cam_end", 99)


def _wait_arrived(sub, n: int, what: str) -> None:
    wait_until(lambda: sub.arrived >= n, 10, what=what)


def test_client_imports_without_torch_or_pyrender():
    code = textwrap.dedent(
        """
        import importlib.abc, sys

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "pyrender", "OpenGL", "trimesh"):
                    raise ImportError(f"blocked import of {name}")
                return None

        sys.meta_path.insert(0, Block())
        import numpy as np
        import rbpose.client as c
        from rbpose.common.config import BusConfig
        est = c.PoseEstimate("t", "o", "cam", 0, 1, np.array([1.0, 0, 0, 0]), np.array([0, 0, 0.5]), np.eye(6),
                             0.5, "ok")
        assert c.PoseEstimate.decode(est.encode()).matrix()[2, 3] == 0.5
        with c.TrackerClient(BusConfig(connect=(), listen=("tcp/127.0.0.1:0",))) as t:
            assert t.workers() == []
        print("OK", sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "pyrender", "OpenGL")))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "OK []", out.stdout


def test_wait_ready_without_services_raises_a_clear_error(bus):
    _, _, conf = bus
    with TrackerClient(conf) as client:
        t0 = time.monotonic()
        with pytest.raises(NotReachableError) as err:
            client.wait_ready(timeout=0.5)
        assert 0.4 < time.monotonic() - t0 < 30.0  # waited its timeout, then gave up
    msg = str(err.value)
    assert "no GPU worker and no filter worker reachable within 0.5 s" in msg, msg
    assert conf.connect[0] in msg and "rbpose gpu-worker" in msg and "rbpose filter-worker" in msg, msg
    assert isinstance(err.value, TimeoutError)


def test_malformed_poses_are_skipped_and_counted(bus):
    _, pub_session, conf = bus
    good = [estimate(frame_id=i) for i in range(3)]
    asym = estimate(frame_id=9, covariance=np.triu(np.ones((6, 6))))
    malformed = [
        b"\x00garbage",
        good[0].encode()[:-5],  # truncated
        TrackCommand("stop", "t1").encode(),  # another message kind on the pose key
        estimate(frame_id=7, quaternion_wxyz=np.array([1.0, 1.0, 0, 0])).encode(),  # not a unit quaternion
        asym.encode(),  # covariance not symmetric
        estimate(frame_id=8, status="confused").encode(),  # unknown status
    ]
    with TrackerClient(conf) as client:
        poses = client.poses(track="t1")
        called: list[PoseEstimate] = []
        cb = client.on_pose(called.append, track="t1")
        pub = _publisher(pub_session, "t1")
        _wait_matched(pub)
        for payload in [good[0].encode(), *malformed, good[1].encode(), good[2].encode()]:
            pub.put(payload)
        got = [poses.get(timeout=5) for _ in range(3)]
        assert [p.frame_id for p in got if p is not None] == [0, 1, 2]
        assert poses.get(timeout=0.3) is None, "a malformed payload leaked through"
        assert wait_until(lambda: len(called) == 3, 5) and [p.frame_id for p in called] == [0, 1, 2]
        assert poses.malformed == len(malformed) and cb.malformed == len(malformed)
        assert poses.received == 3
        assert client.bad.counts["pose_estimate"] == 2 * len(malformed)  # both subscriptions counted them
        pub.undeclare()


def test_filters_by_track_object_and_camera(bus):
    _, pub_session, conf = bus
    sent = [estimate("a", "obj1", "cam0", 0), estimate("b", "obj2", "cam0", 1), estimate("c", "obj1", "cam1", 2)]
    with TrackerClient(conf) as client:
        subs = {
            "all": client.poses(),
            "track b": client.poses(track="b"),
            "obj1": client.poses(object="obj1"),
            "cam1": client.poses(camera="cam1"),
            "obj1 on cam0": client.poses(object="obj1", camera="cam0"),
        }
        pubs = {e.track: _publisher(pub_session, e.track) for e in [*sent, END]}
        for p in pubs.values():
            _wait_matched(p)
        for e in [*sent, END]:
            pubs[e.track].put(e.encode())
        for name, sub in subs.items():  # every subscription but "track b" listens on all tracks' keys
            _wait_arrived(sub, 1 if name == "track b" else 4, f"the messages of subscription {name!r}")
        seen = {name: sorted(p.track for p in iter(lambda s=s: s.get(timeout=0.1), None)) for name, s in subs.items()}
    assert seen == {"all": ["a", "b", "c", "end"], "track b": ["b"], "obj1": ["a", "c"], "cam1": ["c"],
                    "obj1 on cam0": ["a"]}


def test_iterator_ends_cleanly_on_close_and_on_client_close(bus):
    _, pub_session, conf = bus
    with TrackerClient(conf) as client:
        sub = client.poses()
        other = client.poses()
        got: list[int] = []
        finished = threading.Event()

        def consume() -> None:
            for est in sub:
                got.append(est.frame_id)
            finished.set()

        other_done = threading.Event()
        threading.Thread(target=lambda: (list(other), other_done.set()), daemon=True).start()
        threading.Thread(target=consume, daemon=True).start()
        pub = _publisher(pub_session, "t1")
        _wait_matched(pub)
        for i in range(5):
            pub.put(estimate(frame_id=i).encode())
        assert wait_until(lambda: len(got) == 5, 5), got
        assert not finished.is_set()
        sub.close()
        assert finished.wait(10.0), "the iterator did not end after close()"
        assert sub.closed and sub.get(timeout=0.1) is None
        sub.close()  # idempotent
        assert not other_done.is_set()
    assert other_done.wait(2.0), "closing the client must end the iterators of its subscriptions"
    assert got == [0, 1, 2, 3, 4]


def test_callback_errors_are_contained_and_close_from_inside_works(bus, caplog):
    _, pub_session, conf = bus
    with TrackerClient(conf) as client:
        seen: list[int] = []
        box: dict = {}

        def callback(est: PoseEstimate) -> None:
            seen.append(est.frame_id)
            if est.frame_id == 0:
                raise RuntimeError("user bug")
            if est.frame_id == 2:
                box["sub"].close()  # stop from inside the callback

        box["sub"] = sub = client.on_pose(callback)
        pub = _publisher(pub_session, "t1")
        _wait_matched(pub)
        for i in range(5):
            pub.put(estimate(frame_id=i).encode())
        wait_until(lambda: len(seen) >= 3, 10, what="frames 0-2 at the callback")
        assert sub.closed
        # Frames 3 and 4 reach the subscription's thread unless the undeclare (started from inside the callback,
        # on another thread) overtook them: bounded wait, no failure if they never come.
        wait_until(lambda: sub.arrived >= 5, 5)
    assert seen == [0, 1, 2], "poses after close() reached the callback"
    assert "pose callback failed" in caplog.text


def test_asyncio_iteration(bus):
    _, pub_session, conf = bus

    async def consume(client: TrackerClient) -> list[int]:
        got: list[int] = []
        sub = client.poses(track="t1")
        pub = _publisher(pub_session, "t1")
        await asyncio.to_thread(_wait_matched, pub)

        consumed = [asyncio.Event() for _ in range(4)]

        async def produce() -> None:  # lockstep: the next estimate once the consumer has this one
            for i in range(4):
                pub.put(estimate(frame_id=i).encode())
                await consumed[i].wait()

        ticks = 0

        async def heartbeat() -> None:  # the event loop stays free while we wait for poses
            nonlocal ticks
            while not sub.closed:
                ticks += 1
                await asyncio.sleep(0)  # a yield to the other tasks, no wait

        beat = asyncio.create_task(heartbeat())
        producer = asyncio.create_task(produce())
        async for est in sub:
            got.append(est.frame_id)
            consumed[len(got) - 1].set()
            if len(got) == 4:
                sub.close()
        await producer
        await beat
        assert ticks > 3
        return got

    with TrackerClient(conf) as client:
        assert asyncio.run(asyncio.wait_for(consume(client), 10)) == [0, 1, 2, 3]


def test_slow_reader_keeps_the_newest_estimates(bus):
    _, pub_session, conf = bus
    with TrackerClient(conf) as client:
        sub = client.poses(maxsize=3)
        pub = _publisher(pub_session, "t1")
        _wait_matched(pub)
        for i in range(10):
            pub.put(estimate(frame_id=i).encode())
        assert wait_until(lambda: sub.received == 10, 5)
        assert [sub.get(0.5).frame_id for _ in range(3)] == [7, 8, 9] and sub.dropped == 7
        with pytest.raises(ValueError, match="maxsize"):
            client.poses(maxsize=0)


def test_camera_client_publishes_valid_frames_and_refuses_bad_input(bus):
    hub, _, conf = bus
    received: list[Frame] = []
    sub = hub.declare_subscriber(keys.frame("camX"), lambda s: received.append(Frame.decode(s.payload.to_bytes())))
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    with CameraClient("camX", conf) as cam:
        assert cam.wait_for_subscribers(5)
        depth = np.full((48, 64), 0.8, np.float32)
        depth[0, 0] = np.nan
        # Frames go out with DROP congestion control (latest wins): each is awaited before the next, so that
        # a burst dropped on a loaded machine cannot fail the test (it once did).
        assert cam.publish(rgb, K, stamp_ns=123, depth=depth) == 0
        assert wait_until(lambda: len(received) == 1, 5)
        assert cam.publish(rgb, K) == 1
        assert wait_until(lambda: len(received) == 2, 5)
        assert cam.publish(rgb, K, frame_id=10) == 10 and cam.next_frame_id == 11
        with pytest.raises(ValueError, match="uint8"):
            cam.publish(rgb.astype(np.float32), K)
        with pytest.raises(ValueError, match=r"\(3, 3\)"):
            cam.publish(rgb, K[:2])
        with pytest.raises(ValueError, match="focal"):
            cam.publish(rgb, np.diag([0.0, 600.0, 1.0]))
        with pytest.raises(ValueError, match="NaN"):
            cam.publish(rgb, np.where(np.eye(3) > 0, np.nan, 0.0))
        with pytest.raises(ValueError, match="depth must be"):
            cam.publish(rgb, K, depth=np.zeros((10, 10), np.float32))
        with pytest.raises(ValueError, match=">= 0"):
            cam.publish(rgb, K, depth=-depth)
        with pytest.raises(ValueError, match="jpeg_quality"):
            CameraClient("camY", session=hub, jpeg_quality=0)
        assert wait_until(lambda: len(received) == 3, 5)
    with pytest.raises(RuntimeError, match="closed"):
        cam.publish(rgb, K)
    cam.close()  # idempotent
    sub.undeclare()
    first = received[0]
    assert (first.camera, first.frame_id, first.stamp_ns) == ("camX", 0, 123)
    assert np.array_equal(first.rgb(), rgb) and first.depth[0, 0] == 0.0 and first.depth[1, 1] == np.float32(0.8)
    assert [f.frame_id for f in received] == [0, 1, 10]
    assert np.allclose(check_intrinsics(K.tolist()), K)


def test_track_commands_are_validated_before_sending(bus):
    hub, _, conf = bus
    commands: list[TrackCommand] = []
    sub = hub.declare_subscriber(keys.ALL_TRACK_COMMANDS,
                                 lambda s: commands.append(TrackCommand.decode(s.payload.to_bytes())))
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.7]
    with TrackerClient(conf) as client:
        for bad, match in [
            (dict(pose=np.eye(3)), "4x4"),
            (dict(pose=(np.array([1.0, 0, 0]), np.zeros(3))), "quaternion"),
            (dict(pose=np.full((4, 4), np.nan)), "NaN"),
            (dict(pose=np.eye(4)), "z > 0"),  # object at the camera centre
            (dict(bbox=(1, 2, 3)), "x, y, w, h"),
            (dict(bbox=(600, 10, 100, 50), image_size=(640, 480)), "outside"),
        ]:
            with pytest.raises(ValueError, match=match):
                client.start("t1", "006_mustard_bottle", "cam0", **bad)
        with pytest.raises(ValueError, match="invalid track"):
            client.start("bad/track", "006_mustard_bottle", "cam0")
        client.start("t1", "006_mustard_bottle", "cam0", pose=T)
        client.start("t2", "006_mustard_bottle", "cam0", pose=(np.array([1.0, 0, 0, 0]), np.array([0, 0, 0.5])))
        client.reset("t1", bbox=(10, 20, 30, 40))
        client.stop("t2")
        assert wait_until(lambda: len(commands) == 4, 5), commands
    sub.undeclare()
    start, start2, reset, stop = commands
    assert (start.action, start.track, start.object, start.camera) == ("start", "t1", "006_mustard_bottle", "cam0")
    assert np.allclose(start.translation_m, [0, 0, 0.7]) and np.allclose(start.quaternion_wxyz, [1, 0, 0, 0])
    assert np.allclose(start2.translation_m, [0, 0, 0.5])
    assert (reset.action, reset.object, reset.bbox) == ("reset", None, (10.0, 20.0, 30.0, 40.0))
    assert (stop.action, stop.track) == ("stop", "t2")
    assert [c.seq for c in commands] == [1, 2, 3, 4]
