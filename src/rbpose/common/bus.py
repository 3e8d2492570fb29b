"""Zenoh plumbing shared by every service: sessions, latest-wins subscribers, deferred queryables,
liveliness, publishing QoS, shutdown and rate-limited bad-input accounting.

Rules this module encodes (see ``shared/BUS.md``): callbacks never do work — they only hand samples to a
worker thread; frames are latest-wins; a query can be answered later from another thread; services declare a
liveliness token; sessions are closed on SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import zenoh

from .config import BusConfig

log = logging.getLogger("rbpose.bus")

__all__ = [
    "open_session",
    "session",
    "LatestByKey",
    "DeferredQueryable",
    "LivelinessWatcher",
    "BadInputLog",
    "StopFlag",
    "frame_publisher",
    "data_publisher",
    "payload_bytes",
    "FifoSubscriber",
]


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a Zenoh session for ``cfg``. Close it with ``session.close()`` (or use :func:`session`)."""
    return zenoh.open(cfg.to_zenoh())


@contextmanager
def session(cfg: BusConfig) -> Iterator[zenoh.Session]:
    """Context manager: an open session, always closed on exit (an unclosed session can hang at exit)."""
    s = open_session(cfg)
    try:
        yield s
    finally:
        try:
            s.close()
        except Exception:  # closing twice or during interpreter shutdown
            pass


def payload_bytes(sample_or_query: Any) -> bytes:
    """The payload of a sample or query as bytes (b"" when a query carries none)."""
    p = sample_or_query.payload
    return b"" if p is None else p.to_bytes()


def frame_publisher(s: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for bulk latest-wins data (frames): DROP under congestion, express, data priority."""
    return s.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, express=True, priority=zenoh.Priority.DATA
    )


def data_publisher(s: zenoh.Session, key: str, *, reliable_block: bool = False) -> zenoh.Publisher:
    """Publisher for small messages (poses, notices, status) on the interactive priority, so bulk frames
    cannot stall them (zenoh#2584). ``reliable_block`` uses BLOCK congestion control (commands)."""
    cc = zenoh.CongestionControl.BLOCK if reliable_block else zenoh.CongestionControl.DROP
    return s.declare_publisher(key, congestion_control=cc, express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)


class StopFlag:
    """A stop event set by SIGINT/SIGTERM (when installed in the main thread) or by :meth:`set`."""

    def __init__(self, install_signals: bool = True) -> None:
        self.event = threading.Event()
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, frame: Any) -> None:
        log.info("signal %s: stopping", signum)
        self.event.set()

    def set(self) -> None:
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self.event.wait(timeout)


class LatestByKey:
    """Latest-wins subscriber: keeps only the newest sample per key expression (e.g. per camera).

    The Zenoh callback stores the sample and notifies; :meth:`take` (called from a worker thread) returns
    ``{key: payload bytes}`` of everything new since the last call. A slow consumer therefore always sees the
    latest frame of each camera and never builds a backlog. ``dropped`` counts overwritten samples.
    """

    def __init__(self, s: zenoh.Session, key_expr: str, wake: threading.Event | None = None) -> None:
        self._wake = wake
        self._cond = threading.Condition()
        self._latest: dict[str, Any] = {}
        self.received = 0
        self.dropped = 0
        self._sub = s.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._cond:
            k = str(sample.key_expr)
            if k in self._latest:
                self.dropped += 1
            self._latest[k] = sample.payload
            self.received += 1
            self._cond.notify_all()
        if self._wake is not None:
            self._wake.set()

    def take(self, timeout: float | None = None) -> dict[str, bytes]:
        """Wait up to ``timeout`` s for new samples; return and clear them (possibly empty)."""
        with self._cond:
            if not self._latest:
                self._cond.wait(timeout)
            items, self._latest = self._latest, {}
        return {k: p.to_bytes() for k, p in items.items()}

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class FifoSubscriber:
    """Subscriber whose samples are queued (bounded) for a worker thread; overflow drops the oldest."""

    def __init__(
        self, s: zenoh.Session, key_expr: str, maxsize: int = 1024, wake: threading.Event | None = None
    ) -> None:
        self._wake = wake
        self.queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize)
        self.dropped = 0
        self._sub = s.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes())
        while True:
            try:
                self.queue.put_nowait(item)
                if self._wake is not None:
                    self._wake.set()
                return
            except queue.Full:
                try:
                    self.queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class DeferredQueryable:
    """A queryable whose callback only enqueues: queries are answered later, from another thread.

    ``get(timeout)`` returns ``(query, payload bytes, arrival monotonic s)``; reply with
    ``query.reply(query.key_expr, payload)`` and then drop the reference (the query is finalised when dropped).
    When the queue is full the query is answered at once with an error (back-pressure, never silent loss).
    """

    def __init__(
        self, s: zenoh.Session, key_expr: str, maxsize: int = 4096, wake: threading.Event | None = None
    ) -> None:
        self._wake = wake
        self.queue: queue.Queue[tuple[zenoh.Query, bytes, float]] = queue.Queue(maxsize)
        self.refused = 0
        self._q = s.declare_queryable(key_expr, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        item = (query, payload_bytes(query), time.monotonic())
        try:
            self.queue.put_nowait(item)
            if self._wake is not None:
                self._wake.set()
        except queue.Full:
            self.refused += 1
            try:
                query.reply_err(b"worker queue full")
            except Exception:
                pass

    def get(self, timeout: float | None = None) -> tuple[zenoh.Query, bytes, float] | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def get_nowait(self) -> tuple[zenoh.Query, bytes, float] | None:
        return self.get(timeout=0) if not self.queue.empty() else None

    def close(self) -> None:
        try:
            self._q.undeclare()
        except Exception:
            pass


class LivelinessWatcher:
    """Tracks which services of a role are alive, from their liveliness tokens (with history).

    ``alive()`` returns the sorted ids; ``on_change`` (optional) is called from Zenoh's thread with
    ``(ident, joined)`` and must be cheap.
    """

    def __init__(self, s: zenoh.Session, role: str, on_change: Callable[[str, bool], None] | None = None) -> None:
        from rbpose.proto import keys

        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._on_change = on_change
        self._role = role
        self._sub = s.liveliness().declare_subscriber(keys.alive_all(role), self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        from rbpose.proto import keys

        try:
            role, ident = keys.parse_alive(str(sample.key_expr))
        except ValueError:
            return
        joined = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            (self._alive.add if joined else self._alive.discard)(ident)
        if self._on_change is not None:
            self._on_change(ident, joined)

    def alive(self) -> list[str]:
        with self._lock:
            return sorted(self._alive)

    def wait_for(self, n: int = 1, timeout: float = 10.0) -> list[str]:
        """Block until at least ``n`` services are alive (or the timeout); return the ids alive."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ids = self.alive()
            if len(ids) >= n:
                return ids
            time.sleep(0.02)
        return self.alive()

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class BadInputLog:
    """Counts refused messages per kind and logs each kind at most once per ``interval`` seconds."""

    def __init__(self, logger: logging.Logger, interval: float = 5.0) -> None:
        self.counts: dict[str, int] = {}
        self._last: dict[str, float] = {}
        self._logger = logger
        self._interval = interval
        self._lock = threading.Lock()

    def refuse(self, kind: str, reason: str) -> None:
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            now = time.monotonic()
            if now - self._last.get(kind, -1e9) >= self._interval:
                self._last[kind] = now
                self._logger.warning("refused %s (%d so far): %s", kind, self.counts[kind], reason)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def decode(self, cls: Any, payload: bytes, key: str | None = None, key_of: Callable[[Any], str] | None = None):
        """``cls.decode(payload)``, or None (refused, counted, logged) when it is malformed or, given ``key`` and
        ``key_of``, when the message was published on another key than its own ``key_of(message)``."""
        from rbpose.proto import ProtocolError

        try:
            msg = cls.decode(payload)
        except ProtocolError as exc:
            self.refuse(cls.KIND, str(exc))
            return None
        if key is not None and key_of is not None and key_of(msg) != key:
            self.refuse(cls.KIND, f"message for {key_of(msg)} published on {key}")
            return None
        return msg
