"""Bus benchmark: frame pub/sub round trip and query round trip between two processes on loopback.

Prints one JSON object. An echo peer (a second process) republishes every frame it receives and answers
queries; round trips are measured in this process. Runs once with Zenoh shared memory on and once off
(``--shm on|off|both``), and says which.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from rbpose.common.bus import session
from rbpose.common.config import BusConfig

PING = "rbpose/@v1/bench/ping"
PONG = "rbpose/@v1/bench/pong"
QUERY = "rbpose/@v1/bench/query"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=200, help="round trips per payload size")
    parser.add_argument("--shm", choices=("on", "off", "both"), default="both")
    parser.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)  # internal: run the echo peer


def _echo(endpoint: str, shm: bool) -> int:
    cfg = BusConfig(mode="peer", listen=(), connect=(endpoint,), shared_memory=shm)
    with session(cfg) as s:
        pub = s.declare_publisher(PONG)
        s.declare_subscriber(PING, lambda smp: pub.put(smp.payload))
        s.declare_queryable(QUERY, lambda q: q.reply(q.key_expr, q.payload if q.payload is not None else b""))
        print("ready", flush=True)
        sys.stdin.read()  # until the parent closes our stdin
    return 0


def _percentiles(x: list[float]) -> dict[str, float]:
    a = np.asarray(x) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3)}


def _measure(shm: bool, n: int) -> dict:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = BusConfig(mode="peer", listen=(ep,), connect=(), shared_memory=shm)
    out: dict = {"shared_memory": shm}
    with session(cfg) as s:
        child = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rbpose.services.cli",
                "bench",
                "bus",
                "--echo",
                ep,
                "--shm",
                "on" if shm else "off",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            child.stdout.readline()
            got = threading.Event()
            want = [b""]

            def on_pong(smp) -> None:
                if smp.payload.to_bytes()[:8] == want[0]:  # ignore late echoes of earlier messages
                    got.set()

            s.declare_subscriber(PONG, on_pong)
            pub = s.declare_publisher(PING)
            for name, size in (("100B", 100), ("frame_640x480x3", 640 * 480 * 3)):
                body = os.urandom(size - 8)
                rtts = []
                seq = 0

                def next_payload(body: bytes = body) -> bytes:
                    nonlocal seq
                    seq += 1
                    want[0] = seq.to_bytes(8, "little")
                    return want[0] + body

                # Warm up until the route exists.
                end = time.monotonic() + 10
                while time.monotonic() < end:
                    got.clear()
                    pub.put(next_payload())
                    if got.wait(0.2):
                        break
                for _ in range(n):
                    got.clear()
                    payload = next_payload()
                    t0 = time.perf_counter()
                    pub.put(payload)
                    if got.wait(2.0):
                        rtts.append(time.perf_counter() - t0)
                out[f"pubsub_roundtrip_{name}"] = {**_percentiles(rtts), "lost": n - len(rtts)}
            payload = os.urandom(20_000)
            rtts = []
            for _ in range(n):
                t0 = time.perf_counter()
                replies = list(s.get(QUERY, payload=payload, timeout=2.0))
                if replies and replies[0].ok is not None:
                    rtts.append(time.perf_counter() - t0)
            out["query_roundtrip_20KB"] = {**_percentiles(rtts), "lost": n - len(rtts)}
        finally:
            child.stdin.close()
            child.wait(10)
    return out


def run(args: argparse.Namespace) -> int:
    if args.echo:
        return _echo(args.echo, args.shm != "off")
    modes = {"on": [True], "off": [False], "both": [True, False]}[args.shm]
    result = {
        "benchmark": "bus",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "round_trips": args.frames,
        "runs": [_measure(m, args.frames) for m in modes],
        "note": "round trip = publish -> echo process -> back; one-way latency is about half",
    }
    print(json.dumps(result, indent=2))
    return 0
