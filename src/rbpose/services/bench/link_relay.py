"""Link relay: a userspace TCP proxy that makes a loopback link behave like a slow one between two hosts.

Used by ``rbpose bench link`` (nothing else): one router connects to the relay instead of to the other router,
and every byte between them goes through an emulated link with, per direction, a one-way ``delay_ms``, a
bandwidth cap ``rate_mbit`` (0: none) and a bottleneck buffer of ``buffer_bytes``; bytes are counted per
direction. Standalone::

    rbpose bench link_relay --listen 127.0.0.1:7450 --target 127.0.0.1:7447 --delay-ms 20 --rate-mbit 20

prints one JSON object (the byte counters) when it stops (``--duration``, Ctrl-C, or stdin closed with
``--control``). With ``--control`` it prints ``{"ready": true, "port": P}`` and then answers one JSON command per
stdin line with one JSON line: ``{"cmd": "set", "forward": {"delay_ms": 10, "rate_mbit": 20}, "backward": {...}}``
(either direction optional), ``{"cmd": "stats"}``.

The model of each direction: bytes are taken in as they arrive, serialised at the cap (store and forward, in
slices of at most 16 KiB, one shared link per direction for all connections), then held for the delay and
written out, in order. When more than ``buffer_bytes`` wait to be serialised the relay stops reading, so the
sender's TCP stack (and then Zenoh's congestion control) feels the back-pressure, as on a real bottleneck. The
relay's sockets have small kernel buffers (64 KiB) and ``TCP_NODELAY``, so few bytes queue where the model does
not see them. "forward" is client → target (the connecting side to the listening side), "backward" the reverse.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

SLICE = 16 * 1024  # bytes serialised (and written) as one unit
READ_CHUNK = 64 * 1024
SOCKET_BUFFER = 64 * 1024  # SO_RCVBUF / SO_SNDBUF of the relay's sockets


@dataclass(frozen=True)
class Shape:
    """One direction of the emulated link: one-way delay (ms), bandwidth cap (Mbit/s; 0: none) and the
    bottleneck buffer (bytes waiting to be serialised before the relay stops reading)."""

    delay_ms: float = 0.0
    rate_mbit: float = 0.0
    buffer_bytes: int = 256 * 1024

    def __post_init__(self) -> None:
        if not (self.delay_ms >= 0 and self.rate_mbit >= 0 and self.buffer_bytes >= SLICE):
            raise ValueError(f"bad link shape {self}: delay, rate >= 0 and buffer >= {SLICE} bytes")

    def updated(self, values: dict[str, Any]) -> Shape:
        unknown = set(values) - {"delay_ms", "rate_mbit", "buffer_bytes"}
        if unknown:
            raise ValueError(f"unknown link settings {sorted(unknown)}")
        return replace(self, **{k: type(getattr(self, k))(v) for k, v in values.items()})


@dataclass
class Direction:
    """The shared state of one direction: its shape, when the emulated link is free again, and counters."""

    name: str
    shape: Shape = field(default_factory=Shape)
    bytes_in: int = 0  # read from the sender
    bytes_out: int = 0  # written to the receiver
    slices: int = 0
    link_free: float = 0.0  # loop time at which everything admitted so far has been serialised
    max_backlog_bytes: float = 0.0

    def backlog_bytes(self, now: float) -> float:
        """Bytes admitted but not yet serialised (0 without a cap)."""
        rate = self.shape.rate_mbit * 1e6 / 8
        return max(0.0, self.link_free - now) * rate if rate else 0.0

    def admit(self, n: int, now: float) -> float:
        """Take in ``n`` bytes that arrived at ``now``; returns the loop time at which to deliver them."""
        rate = self.shape.rate_mbit * 1e6 / 8
        done = now
        if rate:
            done = max(now, self.link_free) + n / rate
            self.link_free = done
            self.max_backlog_bytes = max(self.max_backlog_bytes, self.backlog_bytes(now))
        self.bytes_in += n
        self.slices += 1
        return done + self.shape.delay_ms / 1e3

    def stats(self) -> dict[str, Any]:
        return {"bytes_in": self.bytes_in, "bytes_out": self.bytes_out, "slices": self.slices,
                "max_backlog_bytes": int(self.max_backlog_bytes), **asdict(self.shape)}


def _tune(sock: socket.socket) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)


class LinkRelay:
    """Relay TCP connections from ``listen`` to ``target`` through an emulated link (see the module docstring).

    Use inside a running asyncio loop: ``await relay.start()`` (returns the port it listens on), ``set_shape``,
    ``stats()``, ``await relay.close()``.
    """

    def __init__(
        self,
        target: tuple[str, int],
        listen: tuple[str, int] = ("127.0.0.1", 0),
        forward: Shape | None = None,
        backward: Shape | None = None,
    ) -> None:
        self.target = target
        self.listen = listen
        self.forward = Direction("forward", forward or Shape())
        self.backward = Direction("backward", backward or Shape())
        self.connections = 0
        self.open_connections = 0
        self.failed_connects = 0
        self._server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task] = set()  # the pipes
        self._handlers: set[asyncio.Task] = set()  # one per connection
        self.port = 0

    async def start(self) -> int:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        _tune(sock)  # accepted sockets inherit the small buffers (the window is negotiated at the handshake)
        sock.bind(self.listen)
        sock.listen(64)
        sock.setblocking(False)
        self._server = await asyncio.start_server(self._on_client, sock=sock)
        self.port = sock.getsockname()[1]
        return self.port

    def set_shape(self, direction: str, values: dict[str, Any]) -> None:
        d = {"forward": self.forward, "backward": self.backward}[direction]
        d.shape = d.shape.updated(values)

    def stats(self) -> dict[str, Any]:
        return {"port": self.port, "connections": self.connections, "open_connections": self.open_connections,
                "failed_connects": self.failed_connects, "forward": self.forward.stats(),
                "backward": self.backward.stats(), "t": time.monotonic()}

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for t in list(self._tasks):  # the pipes: their connections then close
            t.cancel()
        await asyncio.gather(*self._tasks, *self._handlers, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()

    async def _on_client(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        handler = asyncio.current_task()
        if handler is None:
            return
        self._handlers.add(handler)
        try:
            await self._relay(c_reader, c_writer)
        except asyncio.CancelledError:  # the relay is closing
            c_writer.close()
        finally:
            self._handlers.discard(handler)

    async def _relay(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        _tune(sock)
        sock.setblocking(False)
        try:
            await loop.sock_connect(sock, self.target)
        except OSError:
            sock.close()
            self.failed_connects += 1
            c_writer.close()
            return
        t_reader, t_writer = await asyncio.open_connection(sock=sock)
        self.connections += 1
        self.open_connections += 1
        pipes = [asyncio.create_task(self._pipe(c_reader, t_writer, self.forward)),
                 asyncio.create_task(self._pipe(t_reader, c_writer, self.backward))]
        self._tasks.update(pipes)
        try:
            # one side closing (or failing) ends the connection once its bytes are delivered
            _, pending = await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)
            for p in pending:
                p.cancel()
            await asyncio.gather(*pipes, return_exceptions=True)
        finally:
            self._tasks.difference_update(pipes)
            self.open_connections -= 1
            for w in (c_writer, t_writer):
                w.close()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, d: Direction) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()

        async def deliver() -> None:
            while (item := await queue.get()) is not None:
                at, data = item
                wait = at - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                d.bytes_out += len(data)
                await writer.drain()

        sender = asyncio.create_task(deliver())
        try:
            while not sender.done():  # a receiver that failed ends the pipe
                # bottleneck buffer full: stop reading, so that the sender feels the back-pressure
                while (excess := d.backlog_bytes(loop.time()) - d.shape.buffer_bytes) > 0:
                    await asyncio.sleep(excess * 8 / (d.shape.rate_mbit * 1e6))
                try:
                    data = await reader.read(READ_CHUNK)
                except (ConnectionError, OSError):
                    data = b""
                if not data:
                    break
                now = loop.time()
                for i in range(0, len(data), SLICE):
                    part = data[i:i + SLICE]
                    queue.put_nowait((d.admit(len(part), now), part))
            queue.put_nowait(None)
            with contextlib.suppress(ConnectionError, OSError):
                await sender  # deliver what is in flight before the connection is closed
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError, OSError):
                await sender


# ------------------------------------------------------------------------------------------------ command line


def _host_port(value: str) -> tuple[str, int]:
    host, _, port = value.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {value!r}")
    return host, int(port)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=_host_port, default=("127.0.0.1", 0), help="HOST:PORT to accept on")
    parser.add_argument("--target", type=_host_port, required=True, help="HOST:PORT to relay to")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay, each direction (ms)")
    parser.add_argument("--rate-mbit", type=float, default=0.0, help="bandwidth cap, each direction (0: none)")
    parser.add_argument("--buffer-kb", type=float, default=256.0, help="bottleneck buffer, each direction (KiB)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--control", action="store_true", help="JSON commands on stdin, one JSON reply per line")


async def _serve(args: argparse.Namespace) -> dict[str, Any]:
    shape = Shape(args.delay_ms, args.rate_mbit, int(args.buffer_kb * 1024))
    relay = LinkRelay(args.target, args.listen, shape, shape)
    port = await relay.start()
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, done.set)
    if args.control:
        print(json.dumps({"ready": True, "port": port}), flush=True)

        def handle(line: str) -> dict[str, Any]:
            try:
                cmd = json.loads(line)
                if cmd.get("cmd") == "set":
                    for direction in ("forward", "backward"):
                        if direction in cmd:
                            relay.set_shape(direction, cmd[direction])
                    return {"ok": True, **relay.stats()}
                if cmd.get("cmd") == "stats":
                    return {"ok": True, **relay.stats()}
                return {"ok": False, "error": f"unknown command {cmd!r}"}
            except (ValueError, TypeError, KeyError, AttributeError) as exc:
                return {"ok": False, "error": str(exc)}

        def read_commands() -> None:  # a thread: stdin is blocking; each command runs on the loop
            for line in sys.stdin:
                if line.strip():
                    reply = asyncio.run_coroutine_threadsafe(_call(handle, line), loop).result()
                    print(json.dumps(reply), flush=True)
            loop.call_soon_threadsafe(done.set)

        threading.Thread(target=read_commands, name="relay-control", daemon=True).start()
    else:
        print(f"rbpose link relay: 127.0.0.1:{port} -> {args.target[0]}:{args.target[1]}", file=sys.stderr)
    try:
        if args.duration:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(done.wait(), args.duration)
        else:
            await done.wait()
    finally:
        stats = relay.stats()
        await relay.close()
    return stats


async def _call(fn, *a: Any) -> Any:
    return fn(*a)


def run(args: argparse.Namespace) -> int:
    stats = asyncio.run(_serve(args))
    print(json.dumps({"bench": "link_relay", "final": True, **stats}), flush=True)
    return 0
