"""The filter worker service: frame notices in, scoring requests out, poses out.

A thin loop around :class:`rbpose.filter_worker.rbpf.RBPFTracker`. It hosts many tracks in one process;
several processes share the tracks by a consistent hash over the live filters (liveliness), so a track moves
to another filter when its host dies. Per frame notice of a track's camera it predicts, sends one
``ScoreRequest`` to a live GPU worker (chosen per track by hash; failover when it dies), and on the reply
updates and publishes a ``PoseEstimate``. At most one request per track is outstanding: frames arriving
meanwhile are latest-wins; a reply later than ``reply_timeout_ms`` is abandoned and a predicted pose marked
``stale`` is published instead of queueing work. All work happens in the loop thread; Zenoh callbacks only
enqueue.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import zlib
from dataclasses import dataclass, field

import numpy as np
import zenoh

from rbpose.common.bus import (
    BadInputLog,
    DeferredQueryable,
    FifoSubscriber,
    LivelinessWatcher,
    StopFlag,
    data_publisher,
)
from rbpose.common.geometry import pose_matrix, quaternion_to_matrix
from rbpose.proto import (
    FrameInfo,
    PoseEstimate,
    ProtocolError,
    ScoreReply,
    ScoreRequest,
    TrackCommand,
    TrackList,
    keys,
)
from rbpose.proto.messages import MAX_TOP_K

from .params import FilterParams
from .rbpf import RBPFTracker, ScoreError, ScoringPlan
from .rotation import RotationGraph

log = logging.getLogger("rbpose.filter_worker")


def owner_of(track: str, live: list[str]) -> str | None:
    """The live filter that hosts ``track`` (stable hash, so every filter agrees without talking)."""
    if not live:
        return None
    return sorted(live)[zlib.crc32(track.encode()) % len(live)]


@dataclass
class FilterOptions:
    """Settings of one filter process. ``params``: defaults for all tracks; ``object_params``: per-object
    overrides (dicts for :meth:`FilterParams.from_dict`); ``reply_timeout_ms``: a reply later than this is
    abandoned and the frame published as stale."""

    filter_id: str = "filter0"
    params: FilterParams = field(default_factory=FilterParams)
    object_params: dict[str, dict] = field(default_factory=dict)
    reply_timeout_ms: float = 250.0
    search_timeout_factor: float = 8.0  # global searches and box initialisations may take this much longer
    seed: int | None = None

    def __post_init__(self) -> None:
        keys.check_id(self.filter_id, "filter id")


@dataclass
class _Outstanding:
    request_id: int
    worker: str
    plan: ScoringPlan
    info: FrameInfo
    sent_s: float
    lost_search: bool = False  # a global search sent while the track is lost / not yet found


@dataclass
class _Track:
    cmd: TrackCommand
    tracker: RBPFTracker | None = None
    last_stamp_ns: int | None = None
    last_frame_id: int | None = None
    outstanding: _Outstanding | None = None
    next_info: FrameInfo | None = None
    status: str = "initialising"
    published: int = 0
    last_published_fid: int = -1
    counters: dict[str, int] = field(default_factory=lambda: {"skipped_frames": 0, "stale": 0, "errors": 0})


class ModelCatalog:
    """Codebooks and rotation graphs per object, loaded once per process (numpy only, no torch)."""

    def __init__(self) -> None:
        self._cache: dict[str, tuple[object, RotationGraph]] = {}

    def get(self, name: str, params: FilterParams):
        from rbpose.aae.codebook import RotationCodebook
        from rbpose.common.paths import model_folder

        if name not in self._cache:
            cb = RotationCodebook.load(model_folder(name))
            self._cache[name] = (cb, RotationGraph.from_codebook(cb, params.rotation_diffusion_deg))
        return self._cache[name]


class FilterWorker:
    """Hosts tracks on an open session until ``stop`` is set."""

    def __init__(
        self, session: zenoh.Session, options: FilterOptions | None = None, catalog: ModelCatalog | None = None
    ) -> None:
        self.session = session
        self.options = options or FilterOptions()
        self.catalog = catalog or ModelCatalog()
        self.known: dict[str, TrackCommand] = {}  # last start/reset command of every track on the bus
        self.tracks: dict[str, _Track] = {}  # tracks hosted here
        self.bad = BadInputLog(log)
        self.counters = {
            "commands": 0,
            "requests": 0,
            "replies": 0,
            "reply_errors": 0,
            "timeouts": 0,
            "poses": 0,
            "no_worker": 0,
        }
        self._wake = threading.Event()
        self._received_ns: dict[tuple[str, int], int] = {}  # (camera, frame id) -> when its notice was taken
        self._replies: queue.Queue[tuple[str, int, bytes | None, str | None]] = queue.Queue()
        self._request_id = 0
        self._rng = np.random.default_rng(self.options.seed)
        self._pose_pubs: dict[str, zenoh.Publisher] = {}

    # -- ownership -----------------------------------------------------------------------------------------
    def _live_filters(self) -> list[str]:
        live = set(self._filters.alive())
        live.add(self.options.filter_id)
        return sorted(live)

    def _rebalance(self) -> None:
        live = self._live_filters()
        me = self.options.filter_id
        for track, cmd in self.known.items():
            if owner_of(track, live) == me and track not in self.tracks:
                log.info("hosting track %s (%s on %s)", track, cmd.object, cmd.camera)
                self.tracks[track] = _Track(cmd)
        for track in [t for t in self.tracks if owner_of(t, live) != me or t not in self.known]:
            log.info("track %s leaves this filter", track)
            del self.tracks[track]

    # -- inputs --------------------------------------------------------------------------------------------
    def _on_command(self, key: str, payload: bytes) -> None:
        cmd = self.bad.decode(TrackCommand, payload, key, lambda c: keys.track_command(c.track))
        if cmd is None:
            return
        prev = self.known.get(cmd.track)
        if prev is not None and (prev.stamp_ns, prev.seq, prev.action) == (cmd.stamp_ns, cmd.seq, cmd.action):
            return  # the same command announced again (a client re-announcing its tracks to a new filter)
        self.counters["commands"] += 1
        if cmd.action == "stop":
            self.known.pop(cmd.track, None)
            self.tracks.pop(cmd.track, None)
            return
        if cmd.action == "reset" and prev is not None:
            cmd.object = cmd.object or prev.object
            cmd.camera = cmd.camera or prev.camera
        if cmd.object is None or cmd.camera is None:
            self.bad.refuse("track_command", f"reset of unknown track {cmd.track!r} without object and camera")
            return
        try:
            self._params_for(cmd)
            self.catalog.get(cmd.object, self.options.params)
        except (ValueError, FileNotFoundError) as exc:
            self.bad.refuse("track_command", f"track {cmd.track!r}: {exc}")
            return
        self.known[cmd.track] = cmd
        self.tracks.pop(cmd.track, None)  # (re)initialise on the next frame

    def _params_for(self, cmd: TrackCommand) -> FilterParams:
        params = FilterParams.from_dict(self.options.object_params.get(cmd.object), self.options.params)
        return FilterParams.from_dict(cmd.params, params) if cmd.params else params

    def _on_reply(self, track: str, request_id: int, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._replies.put((track, request_id, reply.ok.payload.to_bytes(), None))
        else:
            try:
                err = reply.err.payload.to_string()
            except Exception:
                err = "error reply"
            self._replies.put((track, request_id, None, err))
        self._wake.set()

    # -- per frame -----------------------------------------------------------------------------------------
    def _start_tracker(self, tr: _Track, info: FrameInfo) -> None:
        cmd = tr.cmd
        params = self._params_for(cmd)
        codebook, graph = self.catalog.get(cmd.object, params)
        tr.tracker = RBPFTracker(codebook, info.K, params, np.random.default_rng(self._rng.integers(1 << 63)), graph)
        if cmd.quaternion_wxyz is not None:
            tr.tracker.init_from_pose(pose_matrix(quaternion_to_matrix(cmd.quaternion_wxyz), cmd.translation_m))
        elif cmd.bbox is not None:
            tr.tracker.init_from_box(*cmd.bbox)

    def _on_frame(self, track: str, tr: _Track, info: FrameInfo) -> None:
        if tr.last_frame_id is not None and info.frame_id <= tr.last_frame_id:
            key = "duplicate_frames" if info.frame_id == tr.last_frame_id else "old_frames"
            tr.counters[key] = tr.counters.get(key, 0) + 1  # a camera replaying or reordering: ignored, counted
            return
        if tr.outstanding is not None:
            o = tr.outstanding
            big = o.plan.kind in ("search", "init")  # full-codebook requests take longer
            limit_ms = self.options.reply_timeout_ms * (self.options.search_timeout_factor if big else 1.0)
            late = (time.monotonic() - o.sent_s) * 1e3 > limit_ms
            gone = o.worker not in self._gpus.alive()
            if not (late or gone) and o.plan.kind == "search" and tr.tracker.particles is not None:
                self._advance_stale(track, tr, info)  # lost: keep predicting while the search runs
                return
            if not (late or gone):
                if tr.next_info is not None:
                    tr.counters["skipped_frames"] += 1
                tr.next_info = info  # latest wins; sent when the reply is in
                return
            self.counters["timeouts"] += 1
            tr.outstanding = None
            if tr.tracker is not None and tr.tracker.particles is not None:
                self._advance_stale(track, tr, info)
                return
        if tr.tracker is None:
            self._start_tracker(tr, info)
        tracker = tr.tracker
        dt = self._dt(tr, info)
        worker = self._pick_worker(track)
        if worker is None:
            self.counters["no_worker"] += 1
            if tracker.particles is not None:
                self._advance_stale(track, tr, info)
            return
        if tracker.global_search_due:
            lost = tracker.particles is not None
            if lost:
                tracker.predict_only(dt, info.frame_id)
                self._publish(track, tr, info, status="lost")
            plan = tracker.global_search_plan(info.width, info.height, info.frame_id)
            if plan is not None:
                self._send(track, tr, worker, plan, info, lost_search=True)
            self._mark(tr, info)
            return
        if tracker.particles is None:  # waiting for a search result
            self._mark(tr, info)
            return
        plan = tracker.plan(dt, info.frame_id)
        self._mark(tr, info)
        if plan is not None:
            self._send(track, tr, worker, plan, info)
        elif tracker.status == "lost":  # predicted only, until a global search finds the object
            self._publish(track, tr, info, status="lost")

    def _mark(self, tr: _Track, info: FrameInfo) -> None:
        tr.last_frame_id = info.frame_id
        tr.last_stamp_ns = info.stamp_ns

    def _dt(self, tr: _Track, info: FrameInfo) -> float:
        if tr.last_stamp_ns is None or info.stamp_ns <= tr.last_stamp_ns:
            return tr.tracker.params.frame_interval_s if tr.tracker else 1 / 30
        return min((info.stamp_ns - tr.last_stamp_ns) / 1e9, 5.0)

    def _advance_stale(self, track: str, tr: _Track, info: FrameInfo) -> None:
        tr.tracker.predict_only(self._dt(tr, info), info.frame_id)
        self._mark(tr, info)
        tr.counters["stale"] += 1
        status = "lost" if tr.tracker.status == "lost" else "stale"
        self._publish(track, tr, info, status=status)

    def _pick_worker(self, track: str) -> str | None:
        live = self._gpus.alive()
        if not live:
            return None
        return live[zlib.crc32(track.encode()) % len(live)]

    def _send(
        self, track: str, tr: _Track, worker: str, plan: ScoringPlan, info: FrameInfo, lost_search: bool = False
    ) -> None:
        self._request_id += 1
        rid = self._request_id
        # Full-codebook plans (box initialisation, global search) ask for the global top-k only: the (N, M)
        # similarity matrix of a 2048-RoI search would be a 60 MB reply.
        full = plan.support is None
        req = ScoreRequest(
            rid,
            track,
            tr.cmd.object,
            info.camera,
            info.frame_id,
            plan.translations.astype(np.float32),
            support=plan.support,
            all_rotations=False,
            top_k=MAX_TOP_K if full else plan.top_k,
            sent_ns=time.time_ns(),
        )
        tr.outstanding = _Outstanding(rid, worker, plan, info, time.monotonic(), lost_search or plan.kind == "search")
        self.counters["requests"] += 1
        self.session.get(
            keys.score(worker),
            handler=lambda reply: self._on_reply(track, rid, reply),
            payload=req.encode(),
            timeout=max(
                1.0,
                4
                * self.options.reply_timeout_ms
                / 1e3
                * (1 if plan.kind == "track" else self.options.search_timeout_factor),
            ),
        )

    def _handle_reply(self, track: str, request_id: int, payload: bytes | None, err: str | None) -> None:
        tr = self.tracks.get(track)
        if tr is None or tr.outstanding is None or tr.outstanding.request_id != request_id:
            return  # abandoned or for a stopped track
        out = tr.outstanding
        tr.outstanding = None
        info = out.info
        tracker = tr.tracker
        t_reply = time.monotonic()
        reply = None
        if payload is not None:
            try:
                reply = ScoreReply.decode(payload)
            except ProtocolError as exc:
                self.bad.refuse("score_reply", str(exc))
        elif err:
            self.bad.refuse("score_reply", f"worker {out.worker}: {err}")
        if reply is not None and not reply.ok:
            self.counters["reply_errors"] += 1
            log.debug("track %s: worker error: %s", track, reply.error)
            reply = None
        self.counters["replies"] += 1
        status = None
        if reply is None:
            tr.counters["errors"] += 1
            status = "stale"
        else:
            try:
                if out.plan.kind == "search":
                    if tracker.accept_global_search(reply, info.frame_id):
                        c = tracker.particles.weights @ tracker.particles.uvz
                        log.info("track %s: global search on frame %d found the object at (u, v) = (%.0f, %.0f) px, "
                                 "z = %.2f m, similarity %.3f", track, info.frame_id, c[0], c[1], c[2],
                                 float(np.max(reply.best)))
                else:
                    tracker.update(reply, info.frame_id)
            except ScoreError as exc:
                self.bad.refuse("score_reply", f"track {track}: {exc}")
                tr.counters["errors"] += 1
                status = "stale"
        # A search reply may come after predicted poses of later frames went out: never publish backwards.
        if tracker.particles is not None and info.frame_id > tr.last_published_fid:
            self._publish(track, tr, info, status=status, t_reply=t_reply, reply=reply, sent_s=out.sent_s)
        nxt, tr.next_info = tr.next_info, None
        if nxt is not None and track in self.tracks:
            self._on_frame(track, tr, nxt)

    # -- outputs -------------------------------------------------------------------------------------------
    def _publish(
        self,
        track: str,
        tr: _Track,
        info: FrameInfo,
        status: str | None = None,
        t_reply: float | None = None,
        reply: ScoreReply | None = None,
        sent_s: float | None = None,
    ) -> None:
        t0 = time.perf_counter()
        est = tr.tracker.estimate()
        status = status or est.status
        if est.status == "lost":
            status = "lost"
        now_ns = time.time_ns()
        latency = {"filter": (time.perf_counter() - t0) * 1e3}
        if info.publish_ns:
            latency["total"] = (now_ns - info.publish_ns) / 1e6
            received = self._received_ns.get((info.camera, info.frame_id))
            if received is not None:
                latency["frame_in"] = (received - info.publish_ns) / 1e6
        if sent_s is not None and t_reply is not None:
            latency["score_roundtrip"] = (t_reply - sent_s) * 1e3
        if reply is not None:
            for k in ("queue", "crop", "encode", "compare"):
                if k in reply.timings_ms:
                    latency[f"worker_{k}"] = reply.timings_ms[k]
        msg = PoseEstimate(
            track,
            tr.cmd.object,
            info.camera,
            info.frame_id,
            info.stamp_ns,
            est.quaternion,
            est.translation,
            est.covariance,
            float(np.clip(est.confidence, -1, 1)),
            status,
            publish_ns=now_ns,
            latency_ms=latency,
            modes=est.modes[:8] if len(est.modes) else None,
            filter_id=self.options.filter_id,
        )
        pub = self._pose_pubs.get(track)
        if pub is None:
            pub = self._pose_pubs[track] = data_publisher(self.session, keys.pose(track))
        pub.put(msg.encode())
        tr.status = status
        tr.published += 1
        tr.last_published_fid = max(tr.last_published_fid, info.frame_id)
        self.counters["poses"] += 1

    def track_list(self) -> TrackList:
        return TrackList(
            self.options.filter_id,
            [
                {"track": t, "object": tr.cmd.object or "", "camera": tr.cmd.camera or "", "status": tr.status}
                for t, tr in sorted(self.tracks.items())
            ],
        )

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
        now_ns = time.time_ns()
        for info in newest.values():
            self._received_ns[(info.camera, info.frame_id)] = now_ns
        while len(self._received_ns) > 1024:  # forget the oldest (insertion order)
            del self._received_ns[next(iter(self._received_ns))]
        return newest

    # -- loop ----------------------------------------------------------------------------------------------
    def run(self, stop: StopFlag | threading.Event) -> None:
        fid = self.options.filter_id
        self._gpus = LivelinessWatcher(self.session, "gpu", on_change=lambda *_: self._wake.set())
        self._filters = LivelinessWatcher(self.session, "filter", on_change=lambda *_: self._wake.set())
        infos = FifoSubscriber(self.session, keys.ALL_FRAME_INFOS, maxsize=4096, wake=self._wake)
        commands = FifoSubscriber(self.session, keys.ALL_TRACK_COMMANDS, wake=self._wake)
        listing = DeferredQueryable(self.session, keys.filter_tracks(fid), wake=self._wake)
        token = self.session.liveliness().declare_token(keys.alive("filter", fid))
        log.info("filter worker %s up", fid)
        try:
            while not stop.is_set():
                self._wake.wait(0.05)
                self._wake.clear()
                while (item := commands.get(timeout=0)) is not None:
                    self._on_command(*item)
                self._rebalance()
                while True:
                    try:
                        track, rid, payload, err = self._replies.get_nowait()
                    except queue.Empty:
                        break
                    self._handle_reply(track, rid, payload, err)
                for info in self._newest_infos(infos).values():
                    for track, tr in list(self.tracks.items()):
                        if tr.cmd.camera == info.camera:
                            try:
                                self._on_frame(track, tr, info)
                            except (ValueError, FileNotFoundError) as exc:
                                self.bad.refuse("track", f"track {track}: {exc}")
                # Abandon replies that never came, even without new frames.
                now = time.monotonic()
                for tr in self.tracks.values():
                    o = tr.outstanding
                    factor = self.options.search_timeout_factor if o is not None and o.plan.kind != "track" else 1.0
                    if o is not None and (now - o.sent_s) * 1e3 > 4 * factor * self.options.reply_timeout_ms:
                        tr.outstanding = None
                        self.counters["timeouts"] += 1
                while (item := listing.get_nowait()) is not None:
                    query, _, _ = item
                    try:
                        query.reply(query.key_expr, self.track_list().encode())
                    except Exception:
                        pass
                    del query
        finally:
            token.undeclare()
            for entity in (listing, commands, infos, self._gpus, self._filters):
                entity.close()
