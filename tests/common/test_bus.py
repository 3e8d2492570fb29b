"""Real Zenoh sessions on loopback (explicit free ports, multicast off): pub/sub and query/reply between two
processes, two clients through ``rbpose router``, latest-wins delivery, liveliness, deferred replies."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import zenoh
from busutil import client_config, hub_config, peer_config, wait_until
from conftest import free_port

from rbpose.common.bus import DeferredQueryable, LatestByKey, LivelinessWatcher, session
from rbpose.proto import Frame, keys

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def _child(code: str, endpoint: str) -> subprocess.Popen:
    """Run ``code`` in a fresh Python process (spawned, never forked with a live session)."""
    prelude = textwrap.dedent(
        f"""
        import sys, time, numpy as np, zenoh
        sys.path.insert(0, {os.path.join(os.path.dirname(__file__), "..")!r})
        from busutil import peer_config
        from rbpose.common.bus import session
        from rbpose.proto import Frame, keys
        ENDPOINT = {endpoint!r}
        """
    )
    return subprocess.Popen([sys.executable, "-c", prelude + textwrap.dedent(code)])


def test_frame_pubsub_between_processes(endpoint):
    got: list[Frame] = []
    with session(hub_config(endpoint)) as s:
        s.declare_subscriber(keys.frame("cam0"), lambda smp: got.append(Frame.decode(smp.payload.to_bytes())))
        child = _child(
            """
            rgb = (np.arange(480 * 640 * 3) % 253).astype(np.uint8).reshape(480, 640, 3)
            with session(peer_config(ENDPOINT)) as s:
                pub = s.declare_publisher(keys.frame("cam0"))
                for i in range(100):
                    pub.put(Frame.from_rgb("cam0", i, time.time_ns(), np.eye(3), rgb).encode())
                    time.sleep(0.05)
            """,
            endpoint,
        )
        try:
            assert wait_until(lambda: len(got) >= 3, 20), "no frame arrived"
        finally:
            child.kill()
            child.wait()
    f = got[-1]
    assert (f.width, f.height) == (640, 480)
    assert np.array_equal(f.rgb(), (np.arange(480 * 640 * 3) % 253).astype(np.uint8).reshape(480, 640, 3))


def test_query_reply_between_processes(endpoint):
    with session(hub_config(endpoint)) as s:
        child = _child(
            """
            with session(peer_config(ENDPOINT)) as s:
                q = s.declare_queryable("rbpose/@v1/test/echo", lambda query: query.reply(query.key_expr,
                                        b"echo:" + query.payload.to_bytes()))
                time.sleep(30)
            """,
            endpoint,
        )
        try:
            reply = None
            end = time.monotonic() + 20
            while reply is None and time.monotonic() < end:
                for r in s.get("rbpose/@v1/test/echo", payload=b"ping", timeout=1.0):
                    if r.ok is not None:
                        reply = r.ok.payload.to_bytes()
                if reply is None:
                    time.sleep(0.1)
            assert reply == b"echo:ping"
        finally:
            child.kill()
            child.wait()


def test_two_clients_through_router():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [sys.executable, "-m", "rbpose.services.cli", "router", "--listen", ep], stdout=subprocess.PIPE, text=True
    )
    try:
        assert "listening" in router.stdout.readline()
        got = []
        with session(client_config(ep)) as a, session(client_config(ep)) as b:
            b.declare_subscriber("rbpose/@v1/test/x", lambda smp: got.append(smp.payload.to_bytes()))
            assert wait_until(lambda: (a.put("rbpose/@v1/test/x", b"hi"), bool(got))[1], 10, 0.1)
        assert got[0] == b"hi"
    finally:
        router.terminate()
        assert router.wait(10) == 0, "router did not stop cleanly on SIGTERM"


def test_slow_subscriber_keeps_only_latest(endpoint):
    with session(hub_config(endpoint)) as a, session(peer_config(endpoint)) as b:
        latest = LatestByKey(b, keys.ALL_FRAMES)
        time.sleep(0.5)
        # Reliable publishers (BLOCK), so every frame of the burst arrives and only the subscriber drops.
        pub = a.declare_publisher(keys.frame("cam0"), congestion_control=zenoh.CongestionControl.BLOCK)
        pub1 = a.declare_publisher(keys.frame("cam1"), congestion_control=zenoh.CongestionControl.BLOCK)
        rgb = np.zeros((48, 64, 3), np.uint8)
        # Warm up until both routes are established, then burst.
        assert wait_until(
            lambda: (pub.put(Frame.from_rgb("cam0", 0, 0, K, rgb).encode()),
                     pub1.put(Frame.from_rgb("cam1", 0, 0, K, rgb).encode()), len(latest.take(0.05)) == 2)[-1], 10)
        before = latest.received
        for i in range(1, 51):
            pub.put(Frame.from_rgb("cam0", i, i, K, rgb).encode())
            pub1.put(Frame.from_rgb("cam1", 1000 + i, i, K, rgb).encode())
        assert wait_until(lambda: latest.received - before >= 100, 10), latest.received - before
        time.sleep(0.2)  # the slow consumer only now looks
        items = latest.take(timeout=1)
        ids = {k: Frame.decode(v).frame_id for k, v in items.items()}
        assert ids == {keys.frame("cam0"): 50, keys.frame("cam1"): 1050}
        assert latest.dropped >= 98
        assert latest.take(timeout=0.05) == {}


def test_liveliness_sees_process_die(endpoint):
    with session(hub_config(endpoint)) as s:
        watcher = LivelinessWatcher(s, "gpu")
        child = _child(
            """
            with session(peer_config(ENDPOINT)) as s:
                tok = s.liveliness().declare_token(keys.alive("gpu", "w7"))
                time.sleep(60)
            """,
            endpoint,
        )
        try:
            assert wait_until(lambda: watcher.alive() == ["w7"], 20)
            child.kill()  # like kill -9: the token must vanish with the process
            assert wait_until(lambda: watcher.alive() == [], 15)
        finally:
            child.kill()
            child.wait()


def test_deferred_queryable_answers_from_another_thread(endpoint):
    with session(hub_config(endpoint)) as a, session(peer_config(endpoint)) as b:
        dq = DeferredQueryable(a, "rbpose/@v1/test/later")

        def answer():
            item = dq.get(timeout=10)
            assert item is not None
            query, payload, _ = item
            time.sleep(0.1)  # answered well after the callback returned
            query.reply(query.key_expr, payload[::-1])
            del query

        t = threading.Thread(target=answer)
        t.start()
        time.sleep(0.5)
        replies = [
            r.ok.payload.to_bytes()
            for r in b.get("rbpose/@v1/test/later", payload=b"abc", timeout=5)
            if r.ok is not None
        ]
        t.join()
        assert replies == [b"cba"]


def test_zenoh_config_is_loopback_without_multicast(endpoint):
    conf = peer_config(endpoint).to_zenoh()
    assert "false" in conf.get_json("scouting/multicast/enabled")
    assert isinstance(zenoh.Config, type)
