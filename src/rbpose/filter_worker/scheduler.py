"""What a filter worker does with each event, decided without a bus: the filter worker's scheduler.

:class:`FilterScheduler` is pure in the way :class:`rbpose.gpu_worker.batcher.Batcher` is: it is given
decoded messages and the time (an injected monotonic clock), and answers with *actions* — score this plan on
that GPU worker (:class:`SendScore`), publish this pose (:class:`PublishPose`). The service
(:mod:`rbpose.filter_worker.service`) is the thin loop around it that decodes messages from the bus, feeds
them in and carries the actions out. Everything a filter worker decides lives here, once:

- **ownership**: which filter hosts a track and which GPU worker scores it, by one consistent hash over the
  live ids (:func:`owner_of`), so every process agrees without talking and a track moves when its host dies;
- **what is outstanding**: one scoring request per track, or two with ``max_in_flight`` 2 (the second
  planned on top of the first's unmeasured prediction, docs/algorithm.md §11.7: the pose period is no longer
  the round trip) — sent only once the first has been out as long as the worker takes to score one (its
  reported crop + encode + compare time, smoothed), so that it overlaps the link, never the worker's queue;
  frames arriving meanwhile are latest-wins (the newest is planned when a reply is in or the second may go,
  the ones it replaced are counted as skipped);
- **reply time limits** (:func:`reply_limits`, one rule): a reply later than ``late_s`` is given up when the
  next frame comes, and that frame is predicted and published ``stale``; without new frames it is given up
  after ``abandon_s``; the bus query itself times out after ``query_s``. Full-codebook requests (box
  initialisation, global search) get ``search_timeout_factor`` times longer;
- **the frame's path through the tracker**: duplicate / older frames are ignored and counted, a lost track
  is predicted and searched, a track waiting for its first search result is not planned, stale frames are
  predicted (the track's life itself is the tracker's: :class:`rbpose.filter_worker.rbpf.RBPFTracker`).

Tests drive it with a fake clock and a real scorer or the synthetic measurement model, deterministically
(``tests/filter_worker/test_scheduler.py``).
"""

from __future__ import annotations

import logging
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from rbpose.common.geometry import pose_matrix, quaternion_to_matrix
from rbpose.proto import FrameInfo, PoseEstimate, ScoreReply, ScoreRequest, TrackCommand, TrackList, keys
from rbpose.proto.messages import MAX_TOP_K

from .budget import BudgetChoice, ParticleBudget
from .lifecycle import too_ambiguous
from .likelihood import likelihood_reach
from .params import FilterParams
from .rbpf import RBPFTracker, ScoreError, ScoringPlan
from .refinement import RefinedChain, published_refined, recentred
from .rotation import RotationGraph

log = logging.getLogger("rbpose.filter_worker")

Clock = Callable[[], float]
"""Monotonic seconds (``time.monotonic`` in the service, a fake in tests)."""

WallClock = Callable[[], int]
"""Wall-clock nanoseconds since the epoch (``time.time_ns``), for stamps and latencies on the wire."""

Refuse = Callable[[str, str], None]
"""``refuse(kind, reason)``: a bad input, counted and logged by the caller (:class:`rbpose.common.bus.BadInputLog`)."""


def owner_of(key: str, live: Iterable[str]) -> str | None:
    """The live id that owns ``key`` (a track): ``sorted(live)[crc32(key) % len(live)]``, None if none is live.

    The one consistent hash of the project: the filter that hosts a track and the GPU worker that scores it
    are both chosen by it, so every process agrees without talking and nothing moves while membership holds.
    """
    ids = sorted(live)
    if not ids:
        return None
    return ids[zlib.crc32(key.encode()) % len(ids)]


@dataclass
class FilterOptions:
    """Settings of one filter process. ``params``: defaults for all tracks; ``object_params``: per-object
    overrides (dicts for :meth:`FilterParams.from_dict`); ``reply_timeout_ms``: a reply later than this is
    given up and the frame published as stale (see :func:`reply_limits`)."""

    filter_id: str = "filter0"
    params: FilterParams = field(default_factory=FilterParams)
    object_params: dict[str, dict] = field(default_factory=dict)
    reply_timeout_ms: float = 250.0
    # tracking requests a track may have in flight: 1 (the pose period is the scoring round trip) or 2 (the next
    # frame is planned before the reply is in; for a GPU worker across a slow link, docs/algorithm.md §11.7)
    max_in_flight: int = 1
    search_timeout_factor: float = 8.0  # global searches and box initialisations may take this much longer
    # the adaptive compute budget (docs/algorithm.md §16): a track's scoring round trip aims at this fraction of
    # its camera's period, with between params.min_particles and params.n_particles particles; None: off (every
    # frame scores n_particles — lockstep evaluation turns it off, machine speed must not matter there)
    budget_fraction: float | None = 0.8
    seed: int | None = None
    # the cameras publish a frame only once every track's pose of the last one is out (lockstep evaluation): a
    # lost track's pose of a frame it searches then goes out with the search's result instead of at once, so
    # the frame a find lands on does not depend on how long the search took
    lockstep: bool = False

    def __post_init__(self) -> None:
        keys.check_id(self.filter_id, "filter id")
        if self.budget_fraction is not None and not (0.0 < self.budget_fraction <= 4.0):
            raise ValueError(f"budget_fraction must be in (0, 4] or None (off), got {self.budget_fraction!r}")
        if self.max_in_flight not in (1, 2):
            raise ValueError(f"max_in_flight must be 1 or 2, got {self.max_in_flight!r}")


@dataclass(frozen=True)
class ReplyLimits:
    """How long a scoring reply may take, in seconds (:func:`reply_limits`)."""

    late_s: float  # given up when the next frame of the track comes (that frame goes out stale)
    abandon_s: float  # given up anyway, without new frames
    query_s: float  # the bus query's own timeout


LOCKSTEP_REPLY_S = 30.0
"""In lockstep every reply is waited for this long (late, abandon and query alike): no frame comes before the
last one's poses are out, and a reply given up for being slow would make the figures depend on the machine's
load (session 16: a loaded 2-core machine abandoned replies after 1 s and two runs differed)."""


def reply_limits(options: FilterOptions, kind: str) -> ReplyLimits:
    """The one rule for reply time limits of a plan of ``kind`` ("track" | "init" | "search"):
    ``late = reply_timeout × (search_timeout_factor for full-codebook plans, else max_in_flight)``,
    ``abandon = 4 × late``, ``query = max(1 s, abandon)``; in lockstep all three are :data:`LOCKSTEP_REPLY_S`.
    A tracking request sent while another is in flight waits behind it at the worker, so with ``max_in_flight``
    2 its round trip is up to twice as long (measured over a 20 ms link: p99 210-290 ms against 140-180 ms with
    one)."""
    if options.lockstep:
        return ReplyLimits(LOCKSTEP_REPLY_S, LOCKSTEP_REPLY_S, LOCKSTEP_REPLY_S)
    factor = float(options.max_in_flight) if kind == "track" else options.search_timeout_factor
    late = options.reply_timeout_ms / 1e3 * factor
    return ReplyLimits(late, 4.0 * late, max(1.0, 4.0 * late))


@dataclass(frozen=True)
class SendScore:
    """Action: send ``request`` to GPU worker ``worker`` as a bus query with timeout ``query_timeout_s``."""

    track: str
    worker: str
    request: ScoreRequest
    query_timeout_s: float


@dataclass(frozen=True)
class PublishPose:
    """Action: publish ``estimate`` on the track's pose key."""

    estimate: PoseEstimate


Action = SendScore | PublishPose


@dataclass
class Outstanding:
    """A scoring request of a track in flight (``sent_s`` on the scheduler's clock)."""

    request_id: int
    worker: str
    plan: ScoringPlan
    info: FrameInfo
    sent_s: float
    lost_search: bool = False  # a global search sent while the track is lost / not yet found


@dataclass
class HostedTrack:
    """A track hosted by this filter: its command, tracker (made on its first frame) and bookkeeping."""

    cmd: TrackCommand
    tracker: RBPFTracker | None = None
    last_stamp_ns: int | None = None
    last_frame_id: int | None = None
    in_flight: list[Outstanding] = field(default_factory=list)  # oldest first
    next_info: FrameInfo | None = None
    status: str = "initialising"
    worker_s: float | None = None  # the worker's own time per request (crop + encode + compare), smoothed
    published: int = 0
    last_published_fid: int = -1
    counters: dict[str, int] = field(default_factory=lambda: {"skipped_frames": 0, "stale": 0, "errors": 0})
    refined: RefinedChain = field(default_factory=RefinedChain)  # region-based refinement (refinement.py)
    budget: ParticleBudget | None = None  # the compute budget (budget.py), made with the tracker
    budget_choice: BudgetChoice | None = None  # its latest choice, said with the poses
    seen_stamp_ns: int | None = None  # capture stamp of the newest frame seen (planned or not): the camera period
    # tracking requests given up as late, by request id, whose replies may still come: their round trips are
    # still the budget's measurements (a slow machine whose every reply is late must learn it is slow)
    given_up: dict[int, Outstanding] = field(default_factory=dict)


GIVEN_UP_KEPT = 8
"""Requests given up per track whose late replies are still measured by the budget (the newest)."""


def remember_given_up(tr: HostedTrack, gone: list[Outstanding], live_gpus: list[str], now_s: float) -> None:
    """Requests of ``tr`` just given up (late or abandoned; not those whose worker is gone, which says nothing of
    speed): a tracking request's wait tells the budget its round trip was at least that long
    (``ParticleBudget.observe_late``), and it is kept so that its reply, if it comes after all, is measured
    (:func:`measure_late_reply`). Without this a machine on which every reply is late never learns it and
    scores the full count forever, every frame stale (docs/algorithm.md §16)."""
    for o in gone:
        if o.plan.kind != "track" or tr.budget is None or o.worker not in live_gpus:
            continue
        tr.budget.observe_late(len(o.plan.translations), now_s - o.sent_s)
        tr.given_up[o.request_id] = o
        while len(tr.given_up) > GIVEN_UP_KEPT:
            tr.given_up.pop(next(iter(tr.given_up)))


def measure_late_reply(tr: HostedTrack, request_id: int, reply: ScoreReply | None, now_s: float) -> None:
    """The reply of a request given up before (:func:`remember_given_up`): its round trip for the budget."""
    late = tr.given_up.pop(request_id, None)
    if late is not None and reply is not None and reply.ok and tr.budget is not None:
        tr.budget.observe_reply(len(late.plan.translations), now_s - late.sent_s, _worker_compute_s(reply))


def _partition(requests: list[Outstanding], keep) -> tuple[list[Outstanding], list[Outstanding]]:
    """``requests`` split by the predicate ``keep``: (kept, the others), each in the given order."""
    kept, others = [], []
    for o in requests:
        (kept if keep(o) else others).append(o)
    return kept, others


def _worker_time_s(reply: ScoreReply) -> float:
    """The worker's own time for a reply: crop + encode + compare (s), those it reported."""
    return sum(reply.timings_ms.get(k, 0.0) for k in ("crop", "encode", "compare")) / 1e3


def _worker_compute_s(reply: ScoreReply) -> float | None:
    """:func:`_worker_time_s`, or None when the worker did not report its encoding (the budget's input)."""
    return _worker_time_s(reply) if "encode" in reply.timings_ms else None


class ModelCatalog:
    """Codebooks and rotation graphs per object, loaded once per process (numpy only, no torch)."""

    def __init__(self) -> None:
        self._cache: dict[str, tuple[object, RotationGraph]] = {}

    def add(self, name: str, codebook, params: FilterParams | None = None) -> None:
        """Serve ``codebook`` (a :class:`rbpose.aae.codebook.RotationCodebook`) for object ``name`` instead of a
        model folder's (a codebook built in memory, e.g. :func:`rbpose.filter_worker.synthetic.synthetic_codebook`)."""
        p = params or FilterParams()
        self._cache[name] = (codebook, RotationGraph.from_codebook(codebook, p.rotation_diffusion_deg))

    def get(self, name: str, params: FilterParams):
        from rbpose.aae.codebook import RotationCodebook
        from rbpose.common.paths import model_folder

        if name not in self._cache:
            cb = RotationCodebook.load(model_folder(name))
            self._cache[name] = (cb, RotationGraph.from_codebook(cb, params.rotation_diffusion_deg))
        return self._cache[name]


def _log_refusal(kind: str, reason: str) -> None:
    log.warning("refused %s: %s", kind, reason)


class FilterScheduler:
    """The decisions of one filter worker (module docstring); no bus, time from ``clock`` and ``wall_ns``."""

    def __init__(
        self,
        options: FilterOptions | None = None,
        catalog: ModelCatalog | None = None,
        clock: Clock = time.monotonic,
        wall_ns: WallClock = time.time_ns,
        refuse: Refuse = _log_refusal,
    ) -> None:
        self.options = options or FilterOptions()
        self.catalog = catalog or ModelCatalog()
        self.clock = clock
        self.wall_ns = wall_ns
        self.refuse = refuse
        self.known: dict[str, TrackCommand] = {}  # last start/reset command of every track on the bus
        self.tracks: dict[str, HostedTrack] = {}  # tracks hosted here
        self.counters = {"commands": 0, "requests": 0, "replies": 0, "reply_errors": 0, "timeouts": 0, "poses": 0,
                         "no_worker": 0, "pipelined": 0}
        self.filters: list[str] = [self.options.filter_id]
        self.gpus: list[str] = []
        self._received_ns: dict[tuple[str, int], int] = {}  # (camera, frame id) -> when its notice was taken
        self._request_id = 0
        self._rng = np.random.default_rng(self.options.seed)  # for tracks when no seed is set

    # -- membership and commands ---------------------------------------------------------------------------
    def set_live(self, filters: Iterable[str], gpus: Iterable[str]) -> None:
        """The live filter and GPU worker ids (this filter counts as live); tracks move to their owners."""
        self.filters = sorted(set(filters) | {self.options.filter_id})
        self.gpus = sorted(set(gpus))
        me = self.options.filter_id
        for track, cmd in self.known.items():
            if owner_of(track, self.filters) == me and track not in self.tracks:
                log.info("hosting track %s (%s on %s)", track, cmd.object, cmd.camera)
                self.tracks[track] = HostedTrack(cmd)
        for track in [t for t in self.tracks if owner_of(t, self.filters) != me or t not in self.known]:
            log.info("track %s leaves this filter", track)
            del self.tracks[track]

    def on_command(self, cmd: TrackCommand) -> None:
        """A decoded track command (start / reset / stop); hosting follows at the next :meth:`set_live`."""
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
            self.refuse("track_command", f"reset of unknown track {cmd.track!r} without object and camera")
            return
        try:
            self._params_for(cmd)
            self.catalog.get(cmd.object, self.options.params)
        except (ValueError, FileNotFoundError) as exc:
            self.refuse("track_command", f"track {cmd.track!r}: {exc}")
            return
        self.known[cmd.track] = cmd
        self.tracks.pop(cmd.track, None)  # (re)initialise on the next frame

    def _params_for(self, cmd: TrackCommand) -> FilterParams:
        params = FilterParams.from_dict(self.options.object_params.get(cmd.object), self.options.params)
        return FilterParams.from_dict(cmd.params, params) if cmd.params else params

    # -- frames --------------------------------------------------------------------------------------------
    def on_frame(self, info: FrameInfo, received_ns: int | None = None) -> list[Action]:
        """A decoded frame notice (the newest of its camera): what every hosted track of that camera does."""
        if received_ns is not None:
            self._received_ns[(info.camera, info.frame_id)] = received_ns
            while len(self._received_ns) > 1024:  # forget the oldest (insertion order)
                del self._received_ns[next(iter(self._received_ns))]
        actions: list[Action] = []
        for track, tr in list(self.tracks.items()):
            if tr.cmd.camera != info.camera:
                continue
            try:
                self._track_frame(track, tr, info, actions)
            except (ValueError, FileNotFoundError) as exc:
                self.refuse("track", f"track {track}: {exc}")
        return actions

    def _track_frame(self, track: str, tr: HostedTrack, info: FrameInfo, actions: list[Action]) -> None:
        if tr.last_frame_id is not None and info.frame_id <= tr.last_frame_id:
            key = "duplicate_frames" if info.frame_id == tr.last_frame_id else "old_frames"
            tr.counters[key] = tr.counters.get(key, 0) + 1  # a camera replaying or reordering: ignored, counted
            return
        if tr.budget is not None and tr.seen_stamp_ns is not None and info.stamp_ns > tr.seen_stamp_ns:
            tr.budget.observe_period((info.stamp_ns - tr.seen_stamp_ns) / 1e9)
        tr.seen_stamp_ns = max(info.stamp_ns, tr.seen_stamp_ns or 0)
        live, gone = _partition(tr.in_flight, lambda o: not self._give_up(o))
        self.counters["timeouts"] += len(gone)
        remember_given_up(tr, gone, self.gpus, self.clock())
        tr.in_flight = live
        if live:
            if live[-1].plan.kind == "search" and tr.tracker.particles is not None:
                self._advance_stale(track, tr, info, actions)  # lost: keep predicting while the search runs
                return
            if not self._may_pipeline(tr):
                if tr.next_info is not None:
                    tr.counters["skipped_frames"] += 1
                tr.next_info = info  # latest wins; planned when a reply is in or a second request may go
                return
            if tr.next_info is not None:  # this newer frame goes instead
                tr.counters["skipped_frames"] += 1
                tr.next_info = None
        elif gone:  # late, or its worker is gone
            if tr.tracker is not None and tr.tracker.particles is not None:
                self._advance_stale(track, tr, info, actions)
                return
        if tr.tracker is None:
            self._start_tracker(tr, info)
        tracker = tr.tracker
        dt = self._dt(tr, info)
        worker = owner_of(track, self.gpus)
        if worker is None:
            self.counters["no_worker"] += 1
            if tracker.particles is not None:
                self._advance_stale(track, tr, info, actions)
            return
        if tracker.global_search_due:
            if tracker.particles is not None:  # lost: predicted and published while searching
                tracker.predict_only(dt, info.frame_id)
                if not self.options.lockstep:  # in lockstep the search's reply publishes this frame
                    actions.append(self._pose(track, tr, info, status="lost"))
            plan = tracker.global_search_plan(info.width, info.height, info.frame_id)
            if plan is not None:
                actions.append(self._send(track, tr, worker, plan, info, lost_search=True))
            self._mark(tr, info)
            return
        if tracker.particles is None:  # waiting for a search result
            self._mark(tr, info)
            return
        if not tr.in_flight:  # a pipelined frame keeps the count of the plan below it
            tr.budget_choice = tr.budget.choose(reply_limits(self.options, "track").late_s)
        plan = tracker.plan(dt, info.frame_id, pipelined=bool(tr.in_flight), n_particles=tr.budget_choice.n_particles)
        self._mark(tr, info)
        if plan is not None:
            self.counters["pipelined"] += bool(tr.in_flight)
            actions.append(self._send(track, tr, worker, plan, info))
        elif tracker.status == "lost":  # predicted only, until a global search finds the object
            actions.append(self._pose(track, tr, info, status="lost"))

    def second_request_open(self, track: str) -> bool:
        """Whether a frame of ``track`` arriving now would go out as a second request in flight."""
        tr = self.tracks.get(track)
        return tr is not None and tr.tracker is not None and self._may_pipeline(tr)

    def _may_pipeline(self, tr: HostedTrack) -> bool:
        """Whether a frame may be planned while the track's one tracking request is in flight: two allowed, the
        same worker, and the request out for as long as the worker takes to score one — sent earlier, the
        second would only wait in the worker's queue (and its pose be that much older): measured, two requests
        sent at once doubled the latency and cost accuracy in real time (RESULTS.md, session 6)."""
        o = tr.in_flight[-1] if tr.in_flight else None
        return (o is not None and self.options.max_in_flight > len(tr.in_flight) and o.plan.kind == "track"
                and tr.tracker.pipelinable and o.worker == owner_of(tr.cmd.track, self.gpus)
                and tr.worker_s is not None and self.clock() - o.sent_s >= tr.worker_s)

    def _give_up(self, o: Outstanding) -> bool:
        """Whether the request in flight is given up when a new frame comes: late, or its worker gone."""
        late = self.clock() - o.sent_s > reply_limits(self.options, o.plan.kind).late_s
        return late or o.worker not in self.gpus

    def _track_rng(self, track: str) -> np.random.Generator:
        """A track's random generator: with a seed, from (seed, track id) alone — the same track draws the same
        numbers whichever tracks started before it (evaluation runs several scenes at once, in an order that
        depends on timing); without one, fresh entropy."""
        if self.options.seed is None:
            return np.random.default_rng(self._rng.integers(1 << 63))
        return np.random.default_rng([int(self.options.seed), zlib.crc32(track.encode())])

    def _start_tracker(self, tr: HostedTrack, info: FrameInfo) -> None:
        cmd = tr.cmd
        params = self._params_for(cmd)
        codebook, graph = self.catalog.get(cmd.object, params)
        tr.tracker = RBPFTracker(codebook, info.K, params, self._track_rng(cmd.track), graph)
        tr.budget = ParticleBudget(self.options.budget_fraction, min(params.min_particles, params.n_particles),
                                   params.n_particles)
        tr.budget_choice = BudgetChoice(params.n_particles)
        if cmd.quaternion_wxyz is not None:
            tr.tracker.init_from_pose(pose_matrix(quaternion_to_matrix(cmd.quaternion_wxyz), cmd.translation_m))
        elif cmd.bbox is not None:
            tr.tracker.init_from_box(*cmd.bbox)

    @staticmethod
    def _mark(tr: HostedTrack, info: FrameInfo) -> None:
        tr.last_frame_id = info.frame_id
        tr.last_stamp_ns = info.stamp_ns

    @staticmethod
    def _dt(tr: HostedTrack, info: FrameInfo) -> float:
        """Seconds since the track's previous frame by the camera's stamps (its nominal interval when the stamps
        do not advance), at most 5 s."""
        if tr.last_stamp_ns is None or info.stamp_ns <= tr.last_stamp_ns:
            return tr.tracker.params.frame_interval_s if tr.tracker else 1 / 30
        return min((info.stamp_ns - tr.last_stamp_ns) / 1e9, 5.0)

    def _advance_stale(self, track: str, tr: HostedTrack, info: FrameInfo, actions: list[Action]) -> None:
        tr.tracker.predict_only(self._dt(tr, info), info.frame_id)
        self._mark(tr, info)
        tr.counters["stale"] += 1
        status = "lost" if tr.tracker.status == "lost" else "stale"
        actions.append(self._pose(track, tr, info, status=status))

    def _send(
        self, track: str, tr: HostedTrack, worker: str, plan: ScoringPlan, info: FrameInfo, lost_search: bool = False
    ) -> SendScore:
        self._request_id += 1
        rid = self._request_id
        # Full-codebook plans (box initialisation, global search) ask for the global top-k only: the (N, M)
        # similarity matrix of a 2048-RoI search would be a 60 MB reply.
        full = plan.support is None
        params = tr.tracker.params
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
            sent_ns=self.wall_ns(),
            keep_within=0.0 if full else likelihood_reach(params.likelihood_sigma, params.reply_likelihood_floor),
            refine_from=self._refine_from(tr, plan),
            on_surface=plan.on_surface,
        )
        tr.in_flight.append(Outstanding(rid, worker, plan, info, self.clock(), lost_search or plan.kind == "search"))
        self.counters["requests"] += 1
        return SendScore(track, worker, req, reply_limits(self.options, plan.kind).query_s)

    @staticmethod
    def _refine_from(tr: HostedTrack, plan: ScoringPlan) -> np.ndarray | None:
        """The pose a tracking request asks the worker to refine (refinement on, the object's size known)."""
        if plan.kind != "track" or not _refined(tr.tracker):
            return None
        return tr.refined.start_pose(lambda: tr.tracker.estimate().T_cam_obj)

    @staticmethod
    def _fuse_refined(tr: HostedTrack, reply: ScoreReply, frame_id: int) -> None:
        """Accept or reject the reply's refined pose against the updated filter (refinement.py)."""
        tracker = tr.tracker
        p = tracker.params
        if not _refined(tracker):
            return
        if tracker.status == "lost":
            tr.refined.reset()
            return
        cb = tracker.codebook
        center = np.asarray(getattr(cb, "center_m", (0.0, 0.0, 0.0)), np.float64)
        if tr.refined.fuse(reply.refined, reply.refined_contour, frame_id, tracker.estimate(), p,
                           float(cb.diameter_m), getattr(cb, "symmetry", None), center, reply.refine_available,
                           measured_depth=reply.depth_scores is not None and p.depth_sigma is not None):
            T = tr.refined.pose
            tracker.particles = recentred(tracker.particles, T[:3, :3] @ center + T[:3, 3], tracker.K,
                                          p.refine_recentre, tracker.rng)

    # -- replies -------------------------------------------------------------------------------------------
    def on_reply(
        self, track: str, request_id: int, reply: ScoreReply | None, error: str | None = None
    ) -> list[Action]:
        """The answer to request ``request_id`` of ``track``: a decoded reply, or None with the bus's ``error``
        (a reply that did not decode is refused by the caller and given here as None)."""
        tr = self.tracks.get(track)
        at = next((i for i, o in enumerate(tr.in_flight) if o.request_id == request_id), None) if tr else None
        if at is None:
            if tr is not None:
                measure_late_reply(tr, request_id, reply, self.clock())
            return []  # given up (its round trip still measured), superseded, or for a stopped track
        out = tr.in_flight[at]
        tr.in_flight = tr.in_flight[at + 1:]  # an older request still out is superseded (the tracker counts it)
        info = out.info
        tracker = tr.tracker
        t_reply = self.clock()
        if reply is None and error:
            self.refuse("score_reply", f"worker {out.worker}: {error}")
        if reply is not None and not reply.ok:
            self.counters["reply_errors"] += 1
            log.debug("track %s: worker error: %s", track, reply.error)
            reply = None
        self.counters["replies"] += 1
        if reply is not None and out.plan.kind == "track":
            w = _worker_time_s(reply)
            tr.worker_s = w if tr.worker_s is None else 0.8 * tr.worker_s + 0.2 * w
            tr.budget.observe_reply(len(out.plan.translations), t_reply - out.sent_s, _worker_compute_s(reply))
        status = None
        if reply is None:
            tr.counters["errors"] += 1
            status = "stale"
        else:
            try:
                if out.plan.kind == "search":
                    _accept_search(track, tr, reply, info.frame_id)
                elif tracker.update(reply, info.frame_id) and out.plan.kind == "track":  # init: nothing refined
                    self._fuse_refined(tr, reply, info.frame_id)
            except ScoreError as exc:
                self.refuse("score_reply", f"track {track}: {exc}")
                tr.counters["errors"] += 1
                status = "stale"
        actions: list[Action] = []
        # A search reply may come after predicted poses of later frames went out: never publish backwards.
        if tracker.particles is not None and info.frame_id > tr.last_published_fid:
            measured = reply is not None and status is None and out.plan.kind == "track"
            actions.append(self._pose(track, tr, info, status=status, t_reply=t_reply, reply=reply,
                                      sent_s=out.sent_s, measured=measured))
        if tracker.status == "lost":  # lost by this reply, or by the verdict on its pose (_judged)
            tr.in_flight = [o for o in tr.in_flight if o.plan.kind != "track"]  # nothing left to measure
        nxt, tr.next_info = tr.next_info, None
        if nxt is not None and track in self.tracks:
            self._track_frame(track, tr, nxt, actions)
        return actions

    def expire(self) -> None:
        """Give up requests older than their ``abandon_s`` (called every loop turn, new frames or not)."""
        now = self.clock()
        for tr in self.tracks.values():
            kept, gone = _partition(
                tr.in_flight, lambda o: now - o.sent_s <= reply_limits(self.options, o.plan.kind).abandon_s)
            self.counters["timeouts"] += len(gone)
            remember_given_up(tr, gone, self.gpus, now)
            tr.in_flight = kept

    # -- outputs -------------------------------------------------------------------------------------------
    def _pose(
        self,
        track: str,
        tr: HostedTrack,
        info: FrameInfo,
        status: str | None = None,
        t_reply: float | None = None,
        reply: ScoreReply | None = None,
        sent_s: float | None = None,
        measured: bool = False,
    ) -> PublishPose:
        t0 = time.perf_counter()  # the filter's own compute time, a measurement (not a decision)
        est = tr.tracker.estimate()
        status = _judged(tr, est, info.frame_id, status, measured)
        quaternion, translation, covariance = est.quaternion, est.translation, est.covariance
        refined = tr.refined.pose_for(info.frame_id) if status != "lost" else None
        if refined is not None:  # the precise pose the filter agreed with, its covariance, status (refinement.py)
            quaternion, translation, covariance, status = published_refined(refined, covariance, status, tr.tracker)
        now_ns = self.wall_ns()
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
            quaternion,
            translation,
            covariance,
            float(np.clip(est.confidence, -1, 1)),
            status,
            publish_ns=now_ns,
            latency_ms=latency,
            modes=est.modes[:8] if len(est.modes) else None,
            filter_id=self.options.filter_id,
            refined=refined is not None and tr.refined.agreed_on(info.frame_id),
            n_particles=tr.tracker.particles.n if tr.tracker.particles is not None else 0,
            budget_ms=tr.budget_choice.target_ms if tr.budget_choice is not None else 0.0,
            depth_agreement=-1.0 if tr.tracker.life.depth_agreement is None else float(tr.tracker.life.depth_agreement),
            ambiguity=float(np.clip(est.ambiguity, 0.0, 1.0)),
        )
        tr.status = status
        tr.published += 1
        tr.last_published_fid = max(tr.last_published_fid, info.frame_id)
        self.counters["poses"] += 1
        return PublishPose(msg)

    def track_list(self) -> TrackList:
        """The tracks hosted here, for ``rbpose/@v1/filter/<id>/tracks``."""
        return TrackList(
            self.options.filter_id,
            [
                {"track": t, "object": tr.cmd.object or "", "camera": tr.cmd.camera or "", "status": tr.status}
                for t, tr in sorted(self.tracks.items())
            ],
        )


def _judged(tr: HostedTrack, est, frame_id: int, status: str | None, measured: bool) -> str:
    """The status published for ``frame_id`` from the filter's ``est`` (a TrackEstimate) and the caller's
    ``status`` (None: the estimate's). An `ok` frame is published `stale` when the refiner and the filter disagree
    or another rotation fits as well (lifecycle.py); a ``measured`` frame's verdict goes to the track's life, where
    ``doubt_lost_frames`` doubted frames in a row lose it (:meth:`Lifecycle.doubted`)."""
    if est.status == "lost":
        return "lost"
    status = status or est.status
    if status == "ok" and (tr.refined.contradicts(frame_id) or too_ambiguous(est.ambiguity, tr.tracker.params)):
        status = "stale"
    n_doubted, find = tr.tracker.life.doubted_frames + 1, tr.tracker.life.unconfirmed_find
    if measured and est.status in ("ok", "stale") and tr.tracker.doubted(status != "ok"):
        tr.refined.reset()
        log.info("track %s: lost on frame %d, %d measured frames in a row not confirmed%s; searching again",
                 tr.cmd.track, frame_id, n_doubted, " since its find" if find else "")
    return status


def _refined(tracker: RBPFTracker) -> bool:
    """Whether a track's poses are refined: the refinement is on (``refine_gate_d``) and its object's size known."""
    return tracker.params.refine_gate_d is not None and getattr(tracker.codebook, "diameter_m", None) is not None


def _accept_search(track: str, tr: HostedTrack, reply: ScoreReply, frame_id: int) -> None:
    """Give a search reply to its tracker and log a find, or a find the depth refused. A find is not `ok` before
    the filter agreed with a refined pose of it, where the track is refined (refinement.py)."""
    tracker = tr.tracker
    refused = tracker.counters["depth_refused_finds"]
    found = tracker.accept_global_search(reply, frame_id)
    if found and _refined(tracker):
        tr.refined.await_agreement()
    if not found and tracker.counters["depth_refused_finds"] == refused:
        return
    agreement, uvz = tracker.last_find
    log.info("track %s: global search on frame %d %s at (u, v) = (%.0f, %.0f) px, z = %.2f m, similarity %.3f, "
             "depth agreement %s", track, frame_id, "found the object" if found else "refused by the depth: a find",
             uvz[0], uvz[1], uvz[2], float(np.max(reply.best)), "none" if agreement is None else f"{agreement:.3f}")
