"""The link relay of ``rbpose bench link``: a byte stream through it on loopback is delayed and capped as told,
per direction, and every byte is counted (real sockets, the relay's own event loop; generous tolerances)."""

from __future__ import annotations

import asyncio
import json
import statistics
import struct
import subprocess
import sys
import time

import pytest

from rbpose.services.bench.link_relay import LinkRelay, Shape


async def _echo_server() -> tuple[asyncio.AbstractServer, int]:
    async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while data := await reader.read(65536):
                writer.write(data)
                await writer.drain()
        except (asyncio.CancelledError, ConnectionError):  # the test is over
            pass
        writer.close()

    server = await asyncio.start_server(echo, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


async def _one_way_delays(forward: Shape, backward: Shape, n: int = 25) -> tuple[list[float], list[float]]:
    """Send ``n`` small stamped messages to a server through the relay; the server stamps their arrival and
    answers at once; returns the one-way times client -> server and server -> client (ms)."""
    arrivals: list[float] = []

    async def stamp(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while True:
            try:
                data = await reader.readexactly(8)
            except (asyncio.IncompleteReadError, asyncio.CancelledError, ConnectionError):
                break
            now = time.monotonic()
            arrivals.append(now - struct.unpack("d", data)[0])
            writer.write(struct.pack("d", now))
            await writer.drain()
        writer.close()

    server = await asyncio.start_server(stamp, "127.0.0.1", 0)
    relay = LinkRelay(("127.0.0.1", server.sockets[0].getsockname()[1]), forward=forward, backward=backward)
    port = await relay.start()
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    back: list[float] = []
    for _ in range(n):
        writer.write(struct.pack("d", time.monotonic()))
        await writer.drain()
        sent = struct.unpack("d", await reader.readexactly(8))[0]
        back.append(time.monotonic() - sent)
        await asyncio.sleep(0.01)
    writer.close()
    await relay.close()
    server.close()
    return [a * 1e3 for a in arrivals], [b * 1e3 for b in back]


def test_delay_is_applied_per_direction():
    fwd, back = asyncio.run(_one_way_delays(Shape(delay_ms=40), Shape(delay_ms=5)))
    assert len(fwd) == len(back) == 25
    assert 38 <= statistics.median(fwd) <= 60, fwd
    assert 4 <= statistics.median(back) <= 25, back
    fwd0, back0 = asyncio.run(_one_way_delays(Shape(), Shape()))
    assert statistics.median(fwd0) < 10 and statistics.median(back0) < 10, (fwd0, back0)


async def _stream(rate_mbit: float, nbytes: int, backward_rate: float = 0.0) -> dict:
    """Push ``nbytes`` through the relay to an echo server and read them back; times each way."""
    server, sport = await _echo_server()
    relay = LinkRelay(("127.0.0.1", sport), forward=Shape(rate_mbit=rate_mbit), backward=Shape(rate_mbit=backward_rate))
    port = await relay.start()
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    payload = bytes(range(256)) * (nbytes // 256)
    t0 = time.monotonic()

    async def send() -> None:
        writer.write(payload)
        await writer.drain()

    got = bytearray()
    first = last = None
    sender = asyncio.create_task(send())
    while len(got) < len(payload):
        chunk = await reader.read(65536)
        assert chunk, "the relay closed the stream early"
        last = time.monotonic()
        first = first or last
        got += chunk
    await sender
    writer.close()
    stats = relay.stats()
    await relay.close()
    server.close()
    return {"ok": bytes(got) == payload, "seconds": last - t0, "stats": stats, "n": len(payload)}


def test_bandwidth_cap_paces_the_stream_and_counts_every_byte():
    r = asyncio.run(_stream(rate_mbit=20.0, nbytes=1_500_000))
    assert r["ok"]
    mbit = r["n"] * 8 / r["seconds"] / 1e6
    assert 14 <= mbit <= 22, mbit  # capped at 20 Mbit/s (the echo way is uncapped)
    s = r["stats"]
    assert s["forward"]["bytes_in"] == s["forward"]["bytes_out"] == r["n"]
    assert s["backward"]["bytes_out"] == r["n"] and s["connections"] == 1
    assert s["forward"]["max_backlog_bytes"] > 0  # the sender was faster than the cap: it queued
    fast = asyncio.run(_stream(rate_mbit=0.0, nbytes=1_500_000))
    assert fast["ok"] and fast["n"] * 8 / fast["seconds"] / 1e6 > 40  # no cap: much faster than 20 Mbit/s


def test_cap_on_the_way_back_only():
    r = asyncio.run(_stream(rate_mbit=0.0, nbytes=1_000_000, backward_rate=10.0))
    assert r["ok"]
    assert 6 <= r["n"] * 8 / r["seconds"] / 1e6 <= 11


def test_command_line_relay_is_controlled_over_stdin():
    async def serve_and_probe() -> None:
        server, sport = await _echo_server()
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "rbpose.services.cli", "bench", "link_relay", "--target", f"127.0.0.1:{sport}",
            "--control", stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        ready = json.loads(await asyncio.wait_for(proc.stdout.readline(), 30))
        assert ready["ready"] and ready["port"] > 0
        proc.stdin.write(b'{"cmd": "set", "forward": {"delay_ms": 30}, "backward": {"rate_mbit": 5}}\n')
        reply = json.loads(await proc.stdout.readline())
        assert reply["ok"] and reply["forward"]["delay_ms"] == 30 and reply["backward"]["rate_mbit"] == 5
        reader, writer = await asyncio.open_connection("127.0.0.1", ready["port"])
        t0 = time.monotonic()
        writer.write(b"x" * 1000)
        await reader.readexactly(1000)
        assert time.monotonic() - t0 >= 0.029  # the forward delay
        proc.stdin.write(b'{"cmd": "stats"}\n')
        stats = json.loads(await proc.stdout.readline())
        assert stats["forward"]["bytes_out"] == stats["backward"]["bytes_out"] == 1000
        proc.stdin.write(b'{"cmd": "set", "forward": {"colour": 1}}\n')
        assert not json.loads(await proc.stdout.readline())["ok"]
        writer.close()
        proc.stdin.close()
        final = json.loads(await asyncio.wait_for(proc.stdout.readline(), 10))
        assert final["final"] and final["forward"]["bytes_in"] == 1000
        assert await asyncio.wait_for(proc.wait(), 10) == 0
        server.close()

    asyncio.run(serve_and_probe())


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError):
        Shape(delay_ms=-1)
    with pytest.raises(ValueError, match="unknown"):
        Shape().updated({"jitter_ms": 3})
