"""Real Zenoh sessions on loopback (explicit free ports, multicast off): pub/sub and query/reply between two
processes, two clients through ``rbpose router``, latest-wins delivery, liveliness, deferred replies."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading

import numpy as np
import zenoh
from busutil import client_config, hub_config, peer_config, wait_for_matching, wait_until
from conftest import free_port

from rbpose.common.bus import DeferredQueryable, LatestByKey, LivelinessWatcher, session
from rbpose.proto import Frame, keys

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def _child(code: str, endpoint: str) -> subprocess.Popen:
    """Run ``code`` in a fresh Python process (spawned, never forked with a live session)."""
    prelude = textwrap.dedent(
        f"""
        import sys, threading, time, numpy as np, zenoh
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
        # The child publishes (reliably) once its publisher matches this subscriber, then stays until killed.
        child = _child(
            """
            rgb = (np.arange(480 * 640 * 3) % 253).astype(np.uint8).reshape(480, 640, 3)
            with session(peer_config(ENDPOINT)) as s:
                pub = s.declare_publisher(keys.frame("cam0"), congestion_control=zenoh.CongestionControl.BLOCK)
                matched = threading.Event()
                listener = pub.declare_matching_listener(lambda st: st.matching and matched.set())
                if pub.matching_status.matching or matched.wait(20):
                    for i in range(5):
                        pub.put(Frame.from_rgb("cam0", i, time.time_ns(), np.eye(3), rgb).encode())
                threading.Event().wait()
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
                threading.Event().wait()  # until killed
            """,
            endpoint,
        )
        try:
            querier = s.declare_querier("rbpose/@v1/test/echo", timeout=5.0)
            wait_for_matching(querier, timeout=20, what="the child's queryable")
            replies = [r.ok.payload.to_bytes() for r in querier.get(payload=b"ping") if r.ok is not None]
            assert replies == [b"echo:ping"]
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
        # Reliable publishers (BLOCK), so every frame of the burst arrives and only the subscriber drops.
        pub = a.declare_publisher(keys.frame("cam0"), congestion_control=zenoh.CongestionControl.BLOCK)
        pub1 = a.declare_publisher(keys.frame("cam1"), congestion_control=zenoh.CongestionControl.BLOCK)
        rgb = np.zeros((48, 64, 3), np.uint8)
        # Once both publishers reach the subscriber, a burst (no warm-up frames: each sample counts).
        wait_for_matching(pub, pub1, what="the latest-wins subscriber")
        for i in range(1, 51):
            pub.put(Frame.from_rgb("cam0", i, i, K, rgb).encode())
            pub1.put(Frame.from_rgb("cam1", 1000 + i, i, K, rgb).encode())
        assert wait_until(lambda: latest.received >= 100, 10), latest.received
        # the slow consumer only now looks: all 100 have arrived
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
                threading.Event().wait()  # until killed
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
        answered: list[bytes] = []

        def answer():
            items = [dq.get(timeout=10), dq.get(timeout=10)]
            assert None not in items, "the queries did not arrive"
            # The second query arrived through the same link after the first: the first query's callback has
            # returned, and it is answered only now, from this thread.
            for query, payload, _ in items:
                query.reply(query.key_expr, payload[::-1])
                answered.append(payload)
            del items, query

        t = threading.Thread(target=answer)
        t.start()
        querier = b.declare_querier("rbpose/@v1/test/later", timeout=5.0)
        wait_for_matching(querier, what="the deferred queryable")
        first, second = querier.get(payload=b"abc"), querier.get(payload=b"xyz")
        replies = [[r.ok.payload.to_bytes() for r in handler if r.ok is not None] for handler in (first, second)]
        t.join()
        assert answered == [b"abc", b"xyz"]
        assert replies == [[b"cba"], [b"zyx"]]


def test_zenoh_config_is_loopback_without_multicast(endpoint):
    conf = peer_config(endpoint).to_zenoh()
    assert "false" in conf.get_json("scouting/multicast/enabled")
    assert isinstance(zenoh.Config, type)
