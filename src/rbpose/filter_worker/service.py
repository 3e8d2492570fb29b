"""The filter worker service: frame notices in, scoring requests out, poses out.

A thin loop around :class:`rbpose.filter_worker.scheduler.FilterScheduler`, which makes every decision (which
track plans, what is outstanding, reply time limits, ownership by consistent hash) without a bus. This loop
decodes what arrives (track commands, frame notices, score replies, liveliness of filters and GPU workers),
feeds it to the scheduler and carries out its actions: score requests become bus queries to a GPU worker,
poses are published on ``rbpose/@v1/track/<id>/pose``. It hosts many tracks in one process; several
processes share them (a track moves to another filter when its host dies). All work happens in the loop
thread; Zenoh callbacks only enqueue.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import zenoh

from rbpose.common.bus import (
    BadInputLog,
    DeferredQueryable,
    FifoSubscriber,
    LivelinessWatcher,
    StopFlag,
    data_publisher,
)
from rbpose.proto import FrameInfo, ScoreReply, TrackCommand, TrackList, keys

from .scheduler import (
    Action,
    FilterOptions,
    FilterScheduler,
    HostedTrack,
    ModelCatalog,
    PublishPose,
    SendScore,
    owner_of,
)

__all__ = ["FilterOptions", "FilterWorker", "ModelCatalog", "owner_of"]

log = logging.getLogger("rbpose.filter_worker")


class FilterWorker:
    """Hosts tracks on an open session until ``stop`` is set (decisions: :attr:`scheduler`)."""

    def __init__(
        self, session: zenoh.Session, options: FilterOptions | None = None, catalog: ModelCatalog | None = None
    ) -> None:
        self.session = session
        self.bad = BadInputLog(log)
        self.scheduler = FilterScheduler(options, catalog, refuse=self.bad.refuse)
        self.options = self.scheduler.options
        self._wake = threading.Event()
        self._replies: queue.Queue[tuple[str, int, bytes | None, str | None]] = queue.Queue()
        self._pose_pubs: dict[str, zenoh.Publisher] = {}

    @property
    def tracks(self) -> dict[str, HostedTrack]:
        """The tracks hosted here."""
        return self.scheduler.tracks

    @property
    def known(self) -> dict[str, TrackCommand]:
        """The last start / reset command of every track on the bus."""
        return self.scheduler.known

    @property
    def counters(self) -> dict[str, int]:
        return self.scheduler.counters

    def track_list(self) -> TrackList:
        return self.scheduler.track_list()

    # -- inputs --------------------------------------------------------------------------------------------
    def _on_reply(self, track: str, request_id: int, reply: zenoh.Reply) -> None:
        """Zenoh callback: enqueue the reply for the loop thread."""
        if reply.ok is not None:
            self._replies.put((track, request_id, reply.ok.payload.to_bytes(), None))
        else:
            try:
                err = reply.err.payload.to_string()
            except Exception:
                err = "error reply"
            self._replies.put((track, request_id, None, err))
        self._wake.set()

    def _handle_reply(self, track: str, request_id: int, payload: bytes | None, err: str | None) -> None:
        reply = None if payload is None else self.bad.decode(ScoreReply, payload)
        self._execute(self.scheduler.on_reply(track, request_id, reply, err))

    def _newest_infos(self, infos: FifoSubscriber) -> dict[str, FrameInfo]:
        """The newest valid frame notice per camera among those queued (invalid ones are counted): latest
        wins, but only among valid messages, so garbage on a camera's key cannot hide its frames."""
        newest: dict[str, FrameInfo] = {}
        while (item := infos.get(timeout=0)) is not None:
            info = self.bad.decode(FrameInfo, item[1], item[0], lambda i: keys.frame_info(i.camera))
            if info is None:
                continue
            prev = newest.get(info.camera)
            if prev is None or info.frame_id > prev.frame_id:
                newest[info.camera] = info
        return newest

    # -- outputs -------------------------------------------------------------------------------------------
    def _execute(self, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, SendScore):
                track, rid = action.track, action.request.request_id
                # DROP: a query that cannot leave now (the link to the worker's host is down or full) is useless
                # by the time it could; waiting for it would hold back this host's poses queued behind it
                # (zenoh#2584). The scheduler's reply limit then fails it like any lost reply.
                self.session.get(
                    keys.score(action.worker),
                    handler=lambda reply, track=track, rid=rid: self._on_reply(track, rid, reply),
                    payload=action.request.encode(),
                    timeout=action.query_timeout_s,
                    congestion_control=zenoh.CongestionControl.DROP,
                )
            elif isinstance(action, PublishPose):
                track = action.estimate.track
                pub = self._pose_pubs.get(track)
                if pub is None:
                    pub = self._pose_pubs[track] = data_publisher(self.session, keys.pose(track))
                pub.put(action.estimate.encode())

    # -- loop ----------------------------------------------------------------------------------------------
    def run(self, stop: StopFlag | threading.Event) -> None:
        fid = self.options.filter_id
        gpus = LivelinessWatcher(self.session, "gpu", on_change=lambda *_: self._wake.set())
        filters = LivelinessWatcher(self.session, "filter", on_change=lambda *_: self._wake.set())
        infos = FifoSubscriber(self.session, keys.ALL_FRAME_INFOS, maxsize=4096, wake=self._wake)
        commands = FifoSubscriber(self.session, keys.ALL_TRACK_COMMANDS, wake=self._wake)
        listing = DeferredQueryable(self.session, keys.filter_tracks(fid), wake=self._wake)
        token = self.session.liveliness().declare_token(keys.alive("filter", fid))
        log.info("filter worker %s up", fid)
        sched = self.scheduler
        try:
            while not stop.is_set():
                self._wake.wait(0.05)
                self._wake.clear()
                while (item := commands.get(timeout=0)) is not None:
                    key, payload = item
                    cmd = self.bad.decode(TrackCommand, payload, key, lambda c: keys.track_command(c.track))
                    if cmd is not None:
                        sched.on_command(cmd)
                sched.set_live(filters.alive(), gpus.alive())
                while True:
                    try:
                        track, rid, payload, err = self._replies.get_nowait()
                    except queue.Empty:
                        break
                    self._handle_reply(track, rid, payload, err)
                newest = self._newest_infos(infos)
                received_ns = time.time_ns()
                for info in newest.values():
                    self._execute(sched.on_frame(info, received_ns))
                sched.expire()  # give up replies that never came, even without new frames
                while (item := listing.get_nowait()) is not None:
                    query, _, _ = item
                    try:
                        query.reply(query.key_expr, self.track_list().encode())
                    except Exception:
                        pass
                    del query
        finally:
            token.undeclare()
            for entity in (listing, commands, infos, gpus, filters):
                entity.close()
