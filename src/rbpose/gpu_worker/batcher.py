"""Dynamic batching of scoring requests (after Triton's dynamic batcher), pure logic without a bus.

Requests arrive (any object, any camera); each is *ready* once its frame is in the :class:`FrameStore`.
A batch is released when the ready particle count reaches ``max_batch_rois``, the oldest ready request has
waited ``max_wait_ms``, or every track heard from in the last second already has a request ready (waiting
longer could not add company: a track sends its next request only after this one's reply, or with
``--in-flight 2`` while this one is being scored — it is then ready for the next batch). A request whose frame has not
arrived yet waits up to ``frame_wait_ms`` (the filter may have heard the frame notice before the worker got the
pixels); one whose frame was evicted, or that waited too long, is failed with a clear reason.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rbpose.proto import ScoreRequest

from .frames import FrameStore, StoredFrame


@dataclass
class Pending:
    """A decoded request waiting for its batch. ``reply`` is called exactly once by the service."""

    request: ScoreRequest
    arrival_s: float
    reply: Callable[..., None]
    frame: StoredFrame | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def rois(self) -> int:
        return int(self.request.translations.shape[0])


@dataclass
class BatchPolicy:
    """When to release a batch. ``max_batch_rois``: particles per encoder batch (a request is never split,
    so a batch may exceed it by one request). ``max_wait_ms``: the longest a ready request waits for company.
    ``frame_wait_ms``: how long a request for a frame not yet received may wait for it."""

    max_batch_rois: int = 800
    max_wait_ms: float = 4.0
    frame_wait_ms: float = 150.0

    def __post_init__(self) -> None:
        if self.max_batch_rois < 1 or self.max_wait_ms < 0 or self.frame_wait_ms < 0:
            raise ValueError("batch policy values must be positive")


class Batcher:
    """Holds pending requests and decides which to score together."""

    def __init__(self, frames: FrameStore, policy: BatchPolicy | None = None) -> None:
        self.frames = frames
        self.policy = policy or BatchPolicy()
        self.waiting: list[Pending] = []  # frame not yet arrived
        self.ready: list[Pending] = []
        self._recent: dict[str, float] = {}  # track -> arrival of its last request (monotonic s)

    def __len__(self) -> int:
        return len(self.waiting) + len(self.ready)

    def add(self, p: Pending) -> str | None:
        """Queue a request; returns an error string (request refused at once) or None."""
        r = p.request
        self._recent[r.track] = p.arrival_s
        frame = self.frames.get(r.camera, r.frame_id)
        if frame is not None:
            p.frame = frame
            self.ready.append(p)
            return None
        oldest = self.frames.oldest_id(r.camera)
        if oldest is not None and r.frame_id < oldest:
            return f"frame {r.frame_id} of camera {r.camera!r} is gone (oldest kept: {oldest})"
        newest = self.frames.newest_id(r.camera)
        if newest is not None and r.frame_id < newest:
            return f"frame {r.frame_id} of camera {r.camera!r} was never received (newest: {newest})"
        self.waiting.append(p)
        return None

    def on_frame(self) -> None:
        """Move waiting requests whose frame has now arrived to the ready list."""
        still = []
        for p in self.waiting:
            f = self.frames.get(p.request.camera, p.request.frame_id)
            if f is not None:
                p.frame = f
                self.ready.append(p)
            else:
                still.append(p)
        self.waiting = still

    def expired(self, now_s: float) -> list[tuple[Pending, str]]:
        """Remove and return waiting requests whose frame did not come in time (or was skipped)."""
        out, still = [], []
        for p in self.waiting:
            r = p.request
            newest = self.frames.newest_id(r.camera)
            if newest is not None and newest > r.frame_id:
                out.append((p, f"frame {r.frame_id} of camera {r.camera!r} was never received (newest: {newest})"))
            elif (now_s - p.arrival_s) * 1e3 > self.policy.frame_wait_ms:
                if r.camera in self.frames.cameras:
                    wait = self.policy.frame_wait_ms
                    reason = f"frame {r.frame_id} of camera {r.camera!r} did not arrive within {wait} ms"
                else:
                    reason = f"unknown camera {r.camera!r}: no frame received from it"
                out.append((p, reason))
            else:
                still.append(p)
        self.waiting = still
        return out

    def next_deadline(self) -> float | None:
        """Monotonic time at which :meth:`take_batch` or :meth:`expired` next has something to do."""
        times = [p.arrival_s + self.policy.max_wait_ms / 1e3 for p in self.ready[:1]]
        times += [p.arrival_s + self.policy.frame_wait_ms / 1e3 for p in self.waiting[:1]]
        return min(times) if times else None

    def take_batch(self, now_s: float, force: bool = False) -> list[Pending]:
        """The next batch if the policy says so (or ``force``), oldest first; else []."""
        if not self.ready:
            return []
        total = sum(p.rois for p in self.ready)
        oldest_wait_ms = (now_s - self.ready[0].arrival_s) * 1e3
        if not force and total < self.policy.max_batch_rois and oldest_wait_ms < self.policy.max_wait_ms:
            self._recent = {t: a for t, a in self._recent.items() if now_s - a <= 1.0}
            if not set(self._recent) <= {p.request.track for p in self.ready}:
                return []  # a track that sends regularly may still join this batch
        batch, n = [], 0
        while self.ready and (not batch or n + self.ready[0].rois <= self.policy.max_batch_rois):
            p = self.ready.pop(0)
            batch.append(p)
            n += p.rois
        return batch
