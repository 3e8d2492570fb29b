"""The Rao-Blackwellised particle filter of one tracked object (PoseRBPF, docs/algorithm.md §6–11).

One :class:`RBPFTracker` is one track: N translation particles (:mod:`.particles`), each with a rotation
distribution over the codebook on a shared sparse support (:mod:`.rotation`). The scorer (GPU worker) is
outside: the tracker says what to score and consumes the similarities. A frame is

    plan = tracker.plan(dt, frame_id)          # resample if ESS is low, predict (motion + diffusion)
    result = <score plan.translations on plan.support, with plan.top_k global top-k>
    tracker.update(result, frame_id)           # likelihood, marginal weights, rotation posterior
    estimate = tracker.estimate()              # pose, 6×6 covariance, confidence, status, modes

``plan.support`` None means "score every codebook rotation" (initialisation from a box or a global search).
Without a reply for a frame, the predicted state stands (status "stale"); ``predict_only(dt)`` advances a
frame that is not scored at all. Start a track with :meth:`RBPFTracker.init_from_pose`,
:meth:`~RBPFTracker.init_from_box` (the next plan scores ``n_init`` candidates against the full codebook) or
a detector-free :meth:`~RBPFTracker.global_search_plan` + :meth:`~RBPFTracker.accept_global_search`.

Loss: a frame whose best similarity is below ``confidence_threshold`` is bad; after ``lost_after_frames``
bad frames in a row the track is "lost": its frames are predicted with inflated translation noise but not
scored (:meth:`~RBPFTracker.plan` returns None), and :attr:`~RBPFTracker.global_search_due` asks for a
global search every ``search_interval_frames`` frames until one finds the object again. A find is on
probation (status "initialising") until it scores the track's old level (the running mean of its confident
frames minus ``confirm_margin``) within ``confirm_frames`` frames; a find that does not is background that
looks like the object: the track is lost again and the spot is hidden from the next searches. No ground
truth is used anywhere.

Replies are checked before anything changes: NaN/inf, wrong shapes, empty or out-of-range scores raise
:class:`ScoreError` and leave the track as it was. Frames whose id is not newer than the last one, replies
for a frame other than the pending one, and replies with nothing pending are ignored and counted in
:attr:`~RBPFTracker.counters`.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from rbpose.common.geometry import (
    allocentric_to_egocentric,
    egocentric_to_allocentric,
    matrix_to_quaternion,
    pose_matrix,
    quaternion_to_matrix,
    translation_to_uvz,
    uvz_to_translation,
)
from rbpose.common.roi import box_depth, crop_side_px
from rbpose.filter_worker.lifecycle import Lifecycle, Outcome, Phase
from rbpose.filter_worker.likelihood import depth_log_likelihood, log_similarity_likelihood, similarity_likelihood
from rbpose.filter_worker.lookalikes import LookalikeMemory
from rbpose.filter_worker.motion import (
    diffused_rotations,
    interval_ratio,
    motion_noise_std,
    predict_uvz,
    velocity_from_means,
)
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.particles import TranslationParticles
from rbpose.filter_worker.pending import PendingPlan, answered, replayed_prediction, scored_candidates
from rbpose.filter_worker.replies import FrameOrder, ScoreError, Scores, checked_scores
from rbpose.filter_worker.resampling import normalise_log_weights, systematic_resample
from rbpose.filter_worker.rotation import (
    CodebookView,
    RotationGraph,
    RotationPosterior,
    correct_rotations,
    joint_and_marginal,
    rotation_ambiguity,
    rotation_statistics,
)
from rbpose.filter_worker.search import candidates_around, refinement_candidates, search_candidates
from rbpose.proto.camera import Intrinsics

__all__ = ["RBPFTracker", "ScoringPlan", "TrackEstimate", "ScoreError", "TrackStateError", "COUNTERS"]

# Per-axis variance (rad²) of the rotation vector of a uniformly random rotation: E[θ²] / 3 = (π²/3 + 2) / 3.
_UNIFORM_ROTATION_VAR = (math.pi**2 / 3.0 + 2.0) / 3.0
_TINY = 1e-100  # marginals below this are recomputed in the log domain (flushed likelihoods may matter)
_INIT_CHUNK_ROWS = 128  # rows of a full-codebook reply turned into likelihoods at a time (memory bound)

COUNTERS = (
    "updates",
    "predictions",
    "resamples",
    "resizes",
    "support_cuts",
    "duplicate_frames",
    "older_frames",
    "late_replies",
    "unexpected_replies",
    "missed_replies",
    "rejected_replies",
    "degenerate_updates",
    "losses",
    "doubt_losses",
    "recoveries",
    "global_searches",
    "search_misses",
    "confirmed_finds",
    "rejected_finds",
    "depth_refused_finds",
)



class TrackStateError(RuntimeError):
    """A tracker method called in a state where it makes no sense (e.g. plan before initialisation)."""


@dataclass(frozen=True)
class ScoringPlan:
    """What to score for one frame.

    ``translations`` (N, 3) float32 metres (camera frame, z > 0), ``support`` (S,) int32 codebook indices or
    None for all M rotations, ``top_k`` global top-k entries wanted per particle, ``kind`` "track" | "init" |
    "search", ``frame_id`` the frame it belongs to (None if the caller gave none), ``on_surface``: the scorer
    may move the translations onto the frame's observed surface first (depth; docs/algorithm.md §18.5).
    """

    translations: np.ndarray
    support: np.ndarray | None
    top_k: int
    kind: str
    frame_id: int | None = None
    on_surface: bool = False


@dataclass
class TrackEstimate:
    """The filter's estimate of one frame.

    ``T_cam_obj`` (4, 4) in the mesh's own frame (the particles track the codebook's reference point
    ``center_m``; the estimate is moved back to the mesh origin), ``quaternion`` (4,) wxyz egocentric (camera
    frame), ``translation`` (3,) m of the mesh origin,
    ``covariance`` (6, 6) over (x, y, z, rx, ry, rz) (m², rad²; rotation as a left perturbation about the
    camera axes, ROS PoseWithCovariance order), ``confidence`` the frame's best similarity, ``status``
    "initialising" | "ok" | "stale" | "lost", ``modes`` (K, 4) wxyz egocentric rotation modes (dominant
    first; several for symmetric objects), ``mode_masses`` (K,), ``ess`` effective sample size,
    ``support_size`` rotations in the track's support, ``ambiguity`` the posterior's mass far from the
    estimate's rotation (:func:`~rbpose.filter_worker.rotation.rotation_ambiguity`; 1.0 before any rotation
    was scored).
    """

    T_cam_obj: np.ndarray
    quaternion: np.ndarray
    translation: np.ndarray
    covariance: np.ndarray
    confidence: float
    status: str
    modes: np.ndarray
    mode_masses: np.ndarray
    frame_id: int | None = None
    ess: float = 0.0
    support_size: int = 0
    ambiguity: float = 0.0


class RBPFTracker:
    """PoseRBPF track of one object in one camera.

    ``codebook``: the object's rotation codebook (:class:`~rbpose.filter_worker.rotation.CodebookView`);
    ``K`` (3, 3) camera intrinsics or an :class:`~rbpose.proto.camera.Intrinsics` (validated there, the one
    rule); ``params`` (defaults if None); ``rng`` (a fresh generator if None);
    ``graph``: a prebuilt :class:`RotationGraph` of the codebook to share between tracks (built if None).
    """

    def __init__(
        self,
        codebook: CodebookView,
        K: np.ndarray | Intrinsics,
        params: FilterParams | None = None,
        rng: np.random.Generator | None = None,
        graph: RotationGraph | None = None,
    ):
        self.camera = Intrinsics.from_K(K)
        self.codebook = _checked_codebook(codebook)
        # The codebook's reference point (object frame, m) that crops are centred on (RotationCodebook.center_m).
        self._center = np.asarray(getattr(codebook, "center_m", (0.0, 0.0, 0.0)), dtype=np.float64).reshape(3)
        self.K = self.camera.K
        self.params = FilterParams() if params is None else params
        self.rng = np.random.default_rng() if rng is None else rng
        self.graph = _checked_graph(graph or RotationGraph.from_codebook(codebook, self.params.rotation_diffusion_deg),
                                    codebook)
        spacing = getattr(codebook, "spacing_deg", None)
        self._spacing_rad = math.radians(spacing) if _is_real(spacing) and spacing > 0 else self.graph.spacing_rad
        self.particles: TranslationParticles | None = None
        self.rotations: RotationPosterior | None = None
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.life = Lifecycle(self.params)  # the track's life: docs/algorithm.md §11, lifecycle.py
        # the side (px) of the crop at depth z (m; scalar or array) here (rbpose.common.roi.crop_side_px)
        self._crop_side_px = lambda z: crop_side_px(z, self.camera, self.codebook)
        self.lookalikes = LookalikeMemory(self._crop_side_px)  # rejected finds' regions (lookalikes.py)
        self._estimated: tuple[tuple, TrackEstimate] | None = None  # the last estimate and the state it is of
        self._pending: list[PendingPlan] = []  # oldest first; two only when pipelined (docs/algorithm.md §11.7)
        self._pending_search: PendingPlan | None = None
        self._box_candidates: np.ndarray | None = None
        self._velocity = np.zeros(3)
        self._last_mean_uvz: np.ndarray | None = None
        self._elapsed_s = 0.0
        self._order = FrameOrder(self.counters)  # frame ids of the "track" and "search" streams
        self._frame_id: int | None = None
        self._frames_have_depth = False  # whether the last reply carried depth scores
        self.last_find: tuple[float | None, np.ndarray] | None = None  # (depth agreement, candidates' mean uvz)

    # ------------------------------------------------------------------------------------------------ state
    @property
    def n_rotations(self) -> int:
        return self.graph.size

    @property
    def status(self) -> str:
        """ "initialising" | "ok" | "stale" | "lost" (see module docstring)."""
        return self.life.status

    @property
    def confidence(self) -> float:
        """The last scored frame's best similarity."""
        return self.life.confidence

    @property
    def pipelinable(self) -> bool:
        """Whether the next frame can be planned on top of the one tracking plan pending (:meth:`plan`)."""
        return (len(self._pending) == 1 and self._pending[0].plan.kind == "track" and not self.life.lost
                and self._box_candidates is None)

    @property
    def global_search_due(self) -> bool:
        """True when the caller should run :meth:`global_search_plan`: the track has not started (no box, no
        pose: searching is all it can do), or it is lost and ``search_interval_frames`` frames have passed
        since the last search (a search whose reply never came is then replaced)."""
        return self.life.search_due

    # ------------------------------------------------------------------------------------------------ init
    def init_from_pose(self, T_cam_obj: np.ndarray) -> None:
        """Start from a known pose ``T_cam_obj`` (4, 4): every particle at its translation, every rotation
        distribution on the nearest codebook rotation (the first plan spreads them)."""
        T = _checked_pose(T_cam_obj)
        R, t = T[:3, :3], T[:3, 3]
        t = t + R @ self._center  # particles track the codebook's reference point, not the mesh origin
        q_allo = matrix_to_quaternion(egocentric_to_allocentric(R, t))
        n = self.params.n_particles
        uvz = np.repeat(translation_to_uvz(t, self.K)[None, :], n, axis=0)
        nearest = int(self.graph.nearest(q_allo))
        self._reset(TranslationParticles.uniform(uvz), RotationPosterior.concentrated(n, nearest))
        _started_from_outside(self)

    def init_from_box(self, x: float, y: float, w: float, h: float) -> None:
        """Start from a 2D box (pixels, top-left x, y, size w × h) (docs/algorithm.md §11.2).

        ``n_init`` candidates: centre ± U(box_uv_spread_px), depth ``z0 · U(1 ± box_depth_spread)`` with z0 from
        the box size and the object's diameter (:func:`rbpose.common.roi.box_depth`: the candidates end at the
        farthest depth at which the object can fill the box; ``box_to_crop_ratio``, when set, uses the old
        ``codebook crop = ratio × box`` rule instead). The next :meth:`plan` scores them against the full
        codebook; its update keeps the best and spreads the N particles around them.
        """
        vals = (x, y, w, h)
        if not all(_is_real(v) for v in vals) or w <= 0 or h <= 0:
            raise ValueError(f"box must be finite (x, y, w, h) pixels with w, h > 0, got {vals}")
        x, y, w, h = (float(v) for v in vals)
        p = self.params
        z0 = box_depth(w, h, self.camera, self.codebook, p.box_depth_spread, p.box_to_crop_ratio)
        self._set_candidates(candidates_around(np.array([[x + 0.5 * w, y + 0.5 * h, z0]]),
                                               np.array([p.box_uv_spread_px]), p.box_depth_spread, p.n_init, p,
                                               self.rng))
        _started_from_outside(self)

    def _set_candidates(self, uvz: np.ndarray) -> None:
        """Candidates ``uvz`` (n, 3) the next plan scores against the full codebook (an "init" plan; see
        :meth:`init_from_box`)."""
        self._reset(TranslationParticles.uniform(uvz), None)
        self._box_candidates = uvz

    def global_search_plan(self, width: int, height: int, frame_id: int | None = None) -> ScoringPlan | None:
        """A detector-free search: a grid of image centres × ``search_depths_m`` (one layer moved onto the
        observed surface once replies carry depth; :func:`rbpose.filter_worker.search.search_candidates`) scored
        against the full codebook in one request; pass the reply to :meth:`accept_global_search`. A search still
        pending is replaced (counted as a missed reply). Returns None (counted) for a frame id not newer than the
        last search."""
        p = self.params
        on_surface = p.search_on_surface and self._frames_have_depth
        cand, jit = search_candidates(width, height, p, self._crop_side_px, on_surface)  # (checks the size)
        if not self._order.newer(frame_id, "search"):
            return None
        plan = ScoringPlan(_plan_translations(cand, self.K), None, p.global_top_k, "search", frame_id, on_surface)
        if self._pending_search is not None:
            self.counters["missed_replies"] += 1
        self._pending_search = PendingPlan(plan, cand, jit)
        self.life.searched()
        self.counters["global_searches"] += 1
        return plan

    def accept_global_search(self, result: object, frame_id: int | None = None) -> bool:
        """Consume the reply to :meth:`global_search_plan`; re-initialise the track if the frame's best
        similarity reaches ``search_threshold`` (default: ``confidence_threshold``). Returns whether the
        object was found."""
        pending = self._pending_search
        if answered([] if pending is None else [pending], frame_id, self.counters) is None:
            return False
        scores = self._validated(result, pending.plan)
        uvz, jitter = scored_candidates(pending, scores, self.K, self.params.surface_depth_spread_m)
        scores = self.lookalikes.suppressed(uvz, scores)
        threshold = self.params.search_threshold
        self._pending_search, was_lost = None, self.life.lost
        if scores.s_max < (self.params.confidence_threshold if threshold is None else threshold):
            self.counters["search_misses"] += 1
            return False
        if not self._initialise_from_scores(uvz, jitter, scores, pending.plan.frame_id):
            self.counters["search_misses"] += 1  # the colour's find is not where the depth says an object is
            self.counters["depth_refused_finds"] += 1
            return False
        self.life.found()  # on probation when there is a level to meet
        if was_lost and self.life.phase is Phase.TRACKING:
            self.counters["recoveries"] += 1
        if self.params.search_refine_frac > 0:  # coarse to fine: candidates for the next frame (§11.3)
            find = self.particles.weights @ self.particles.uvz
            self._set_candidates(refinement_candidates(uvz, jitter, scores.best, find, self._crop_side_px, self.params,
                                                       pending.plan.on_surface, self.rng))
        return True

    # ------------------------------------------------------------------------------------------------ frames
    def plan(
        self, dt: float, frame_id: int | None = None, pipelined: bool = False, n_particles: int | None = None
    ) -> ScoringPlan | None:
        """Predict the state by ``dt`` seconds and say what to score for frame ``frame_id``.

        Resamples first when ESS < ess_threshold · N. Returns None (and counts it) for a frame id not newer
        than the last one, and None while the track is lost: the frame is predicted but not scored (only a
        global search re-initialises a lost track). A plan still pending (its reply never came) is dropped
        and counted — unless ``pipelined`` and it is the one tracking plan pending: then this frame is planned
        on top of its unmeasured prediction, without resampling, and both stay pending (docs/algorithm.md
        §11.7); the older reply reweights the particles it was made for and this prediction is replayed from
        that posterior with the same translation draws. ``n_particles``: resample to this count first (the
        compute budget's choice, §16; not on a pipelined frame, whose ancestors are the plan's below it).
        """
        keep = pipelined and self.pipelinable
        if not self._begin_frame("plan", dt, frame_id, keep_pending=keep):
            return None
        if self._box_candidates is not None:
            cand = self._box_candidates
            jitter = np.tile(motion_noise_std(self.params.frame_interval_s, self.params), (cand.shape[0], 1))
            plan = ScoringPlan(_plan_translations(cand, self.K), None, self.params.global_top_k, "init", frame_id,
                               self.params.search_on_surface)
            self._pending = [PendingPlan(plan, cand, jitter)]
            return plan
        if keep:
            self._pending[0].base = (self.particles, self.rotations, self._elapsed_s)
        ancestors = self._predict(dt, None if keep else n_particles)
        if self.life.lost:
            # docs/algorithm.md §11.4. Scoring the drifting particles of a lost track lets the relative likelihood pull
            # them to whatever looks most like the object, and revive the track there: measured in the demo,
            # the occluder pushed them to twice the true depth, where a zoomed-in crop of the reappearing
            # bottle scored 0.85–0.93 (a true crop 0.98), and tracking resumed 40–85 cm off.
            return None
        plan = ScoringPlan(
            _plan_translations(self.particles.uvz, self.K),
            self.rotations.support.copy(),
            self.params.global_top_k,
            "track",
            frame_id,
        )
        self._pending.append(PendingPlan(plan, uvz=self.particles.uvz, dt=dt, prior=self.rotations,
                                         ancestors=ancestors if keep else None))
        return plan

    def predict_only(self, dt: float, frame_id: int | None = None) -> bool:
        """Advance a frame that will not be scored (status "stale"). Returns False for an old frame id."""
        if not self._begin_frame("predict_only", dt, frame_id):
            return False
        if self._box_candidates is None:
            self._predict(dt)
        return True

    def update(self, result: object, frame_id: int | None = None) -> bool:
        """Correct the predicted state with the reply ``result`` to the pending plan.

        ``result`` has ``support_sims`` (N, S), ``top_idx`` (N, k), ``top_sims`` (N, k), ``best`` (N,)
        (docs/CONTRACTS.md). Raises :class:`ScoreError` (state unchanged) for unusable scores; returns False
        (counted) when there is no pending plan or ``frame_id`` is not the pending plan's frame.
        """
        at = answered(self._pending, frame_id, self.counters)
        if at is None:
            return False
        pending = self._pending[at]
        scores = self._validated(result, pending.plan)
        if pending.plan.kind == "init":
            if scores.s_max <= 1e-6:
                self._pending = []
                self.counters["degenerate_updates"] += 1
                return True  # nothing resembles the object: keep the box candidates for the next frame
            uvz, jitter = scored_candidates(pending, scores, self.K, self.params.surface_depth_spread_m)
            self._initialise_from_scores(uvz, jitter, scores, pending.plan.frame_id, refuse=False)
            self._pending = []
            return True
        self.counters["missed_replies"] += at  # older plans answered never: this reply supersedes them
        newer = self._pending[at + 1:]
        if pending.base is not None:  # planned on top of: correct the state it was predicted to
            prior_particles, prior_rotations, elapsed = pending.base
        else:
            self._pending = self._pending[at:]
            self._replay()
            prior_particles, prior_rotations, elapsed = self.particles, self.rotations, self._elapsed_s
        with _refusals_counted(self.counters):
            particles, rotations, informative = measurement_update(
                prior_particles, prior_rotations, scores, self.params, self.n_rotations
            )
        if not informative:
            self.counters["degenerate_updates"] += 1
        # commit
        self.particles, self.rotations, self._elapsed_s = particles, rotations, elapsed
        self._pending = newer
        for q in newer:
            q.replay = prior_particles
        self.counters["updates"] += 1
        agreement = _depth_agreement(scores, particles.weights) if informative else None
        _act_on(self, self.life.measured(scores.s_max, agreement))
        self._update_velocity()
        self._settle_loss()
        return True

    def estimate(self) -> TrackEstimate:
        """The current pose estimate (see :class:`TrackEstimate` and :func:`estimate_pose`), computed once per state:
        every step replaces the particles and rotations (never changes them in place), so they identify it."""
        self._require_started("estimate")
        state = (self.particles, self.rotations, self.life.confidence, self.status, self._frame_id)
        if self._estimated is None or not _same_state(self._estimated[0], state):
            self._estimated = state, estimate_pose(self.particles, self.rotations, self.graph, self.K, self._center,
                                                   self.params, self._spacing_rad, *state[2:], self.codebook)
        return self._estimated[1]

    # -------------------------------------------------------------------------------------------- internals
    def _require_started(self, what: str) -> None:
        if self.life.phase is Phase.EMPTY:
            raise TrackStateError(
                f"{what}: track not initialised; call init_from_pose, init_from_box or accept_global_search"
            )

    def _reset(self, particles: TranslationParticles, rotations: RotationPosterior | None) -> None:
        self.particles, self.rotations = particles, rotations
        self._pending = []
        self._box_candidates = None
        self.life.start(from_outside=False)
        self._velocity = np.zeros(3)
        self._last_mean_uvz = None
        self._elapsed_s = 0.0

    def _predict(self, dt: float, n_particles: int | None = None) -> np.ndarray | None:
        """Advance the current state by ``dt`` s: resample when ESS is low (or to ``n_particles`` when that is not
        the current count), move, diffuse the rotations. Returns the resampled particles' ancestors (N',), None
        when not resampled."""
        p = self.params
        particles, rotations = self.particles, self.rotations
        idx = None
        resize = n_particles is not None and n_particles != particles.n
        if resize or particles.ess < p.ess_threshold * particles.n:
            idx = systematic_resample(particles.weights, self.rng, n_particles if resize else None)
            self.counters["resizes"] += resize
            particles, rotations = particles.resampled(idx), rotations.resampled(idx)
            self.counters["resamples"] += 1
        lost = self.life.lost
        uvz = predict_uvz(
            particles.uvz, dt, p, self.rng, None if lost else self._velocity, p.lost_noise_factor if lost else 1.0
        )
        rotations, cuts = diffused_rotations(self.graph, rotations, particles.weights, dt, p)
        self.counters["support_cuts"] += cuts
        self.particles, self.rotations = particles.moved(uvz), rotations
        self._elapsed_s += dt
        self.life.predicted()
        self.counters["predictions"] += 1
        return idx

    def doubted(self, doubt: bool) -> bool:
        """The publisher's verdict on the last measured frame (``doubt``: not `ok` for a doubt of the pose,
        :meth:`Lifecycle.doubted`). True when it lost the track."""
        outcomes = self.life.doubted(doubt)
        self.counters["doubt_losses"] += len(outcomes)
        lost = _act_on(self, outcomes)
        self._settle_loss()
        return lost

    def _settle_loss(self) -> None:
        """A lost track has nothing left to measure: its pending plans' replies are missed and the state is
        brought to the newest planned frame."""
        if self.life.lost and self._pending:
            self._replay()
            self.counters["missed_replies"] += len(self._pending)
            self._pending = []

    def _update_velocity(self) -> None:
        mean = self.particles.weights @ self.particles.uvz
        if self.life.lost:
            self._last_mean_uvz = None
        elif self._last_mean_uvz is not None and self._elapsed_s > 0:
            self._velocity = velocity_from_means(self._last_mean_uvz, mean, self._elapsed_s, self.params)
        if not self.life.lost:
            self._last_mean_uvz = mean
        self._elapsed_s = 0.0

    def _begin_frame(self, what: str, dt: float, frame_id: int | None, keep_pending: bool = False) -> bool:
        """Common start of :meth:`plan` and :meth:`predict_only`: checks, the frame-id order (False for an old
        frame, counted), and dropping the plans whose replies never came (counted) unless ``keep_pending``;
        either way a prediction to replay is made first (the state moves to the newest planned frame)."""
        self._require_started(what)
        interval_ratio(dt, self.params)
        if not self._order.newer(frame_id, "track"):
            return False
        self._frame_id = frame_id
        self._replay()
        if not keep_pending:
            self.counters["missed_replies"] += len(self._pending)
            self._pending = []
        return True

    def _replay(self) -> None:
        """Make the prediction of a pending plan whose older reply came again from that reply's posterior (the
        current state), with its own translation draws (:func:`replayed_prediction`)."""
        for q in self._pending:
            if q.replay is not None:
                self.particles, self.rotations = replayed_prediction(self.graph, self.particles, self.rotations, q,
                                                                     self.params)
                self._elapsed_s += q.dt
                q.replay = None

    def _validated(self, result: object, plan: ScoringPlan) -> Scores:
        """The reply's arrays checked against ``plan`` (:func:`rbpose.filter_worker.replies.checked_scores`);
        a refused reply is counted and leaves the track as it was."""
        with _refusals_counted(self.counters):
            scores = checked_scores(result, plan, self.n_rotations)
        self._frames_have_depth = scores.depth is not None
        return scores

    def _initialise_from_scores(
        self, uvz: np.ndarray, jitter: np.ndarray, scores: Scores, frame_id: int | None, refuse: bool = True
    ) -> bool:
        """Initialise from candidates ``uvz`` (C, 3) scored against the full codebook
        (:func:`particles_from_scores`); the find's best similarity and depth agreement are its first
        measurement. With ``refuse``, a search find the depth refutes (:meth:`Lifecycle.refuted_by_depth`) is no find:
        the state stays as it was and False is returned; without, it is a bad first frame (a box start's
        candidates: the track's life decides)."""
        with _refusals_counted(self.counters):
            particles, rotations, weights = particles_from_scores(uvz, jitter, scores, self.params, self.n_rotations,
                                                                  self.rng)
        agreement = _depth_agreement(scores, weights)
        self.last_find = (agreement, weights @ uvz)  # the last find (search, box start), refused or not
        if refuse and self.life.refuted_by_depth(agreement, find=True):
            return False
        self._reset(particles, rotations)
        self._frame_id = frame_id if frame_id is not None else self._frame_id
        self.counters["updates"] += 1
        _act_on(self, self.life.measured(scores.s_max, agreement))
        self._last_mean_uvz = particles.uvz.mean(axis=0)
        return True


@contextmanager
def _refusals_counted(counters: dict[str, int]) -> Iterator[None]:
    """Count a :class:`ScoreError` raised inside (``rejected_replies``) and let it through."""
    try:
        yield
    except ScoreError:
        counters["rejected_replies"] += 1
        raise


def measurement_update(
    particles: TranslationParticles, prior: RotationPosterior, scores: Scores, p: FilterParams, n_rotations: int
) -> tuple[TranslationParticles, RotationPosterior, bool]:
    """The Rao-Blackwellised correction (docs/algorithm.md §8): rotation likelihoods of each particle from the
    support similarities (N, S), joint and marginal with the prior, particles reweighted by their marginals,
    rotation posteriors corrected (top-k entries added, support cut). Returns (particles, rotations,
    informative): not informative when nothing resembles the object (the prior is kept, weights and rotations).
    Raises :class:`ScoreError` for NaN/inf or out-of-range similarities."""
    if scores.s_max > 1e-6:
        # (S, N) likelihoods from the (N, S) reply: the posterior is rotation-major.
        L = similarity_likelihood(scores.support_sims.T, scores.s_max, p.likelihood_sigma)
        joint, marginal = joint_and_marginal(prior, L)
        if not np.isfinite(marginal).all():
            raise ScoreError("support_sims contain NaN/inf or similarities outside [-1, 1]")
        with np.errstate(divide="ignore"):
            log_marginal = np.log(marginal)
        dead = np.flatnonzero(~(marginal > _TINY))
        if dead.size:  # every likelihood of these particles (nearly) underflowed: redo them in logs
            log_marginal[dead], post = _log_domain_rows(
                scores.support_sims[dead], prior.prob[:, dead].T, scores.s_max, p.likelihood_sigma
            )
            joint[:, dead] = post.T
            marginal[dead] = 1.0
    informative = scores.s_max > 1e-6 and bool(np.isfinite(log_marginal).any())
    if not informative:
        joint, marginal = prior.prob.copy(), np.ones(prior.n_particles)
    else:
        particles = particles.reweighted(log_marginal + _depth_term(scores, p))
    rotations = correct_rotations(prior.support, joint, marginal, particles.weights, scores.top_idx, p.topk_floor,
                                  p.support_max_size, p.support_min_mass, n_rotations)
    return particles, rotations, informative


def particles_from_scores(
    uvz: np.ndarray, jitter: np.ndarray, scores: Scores, p: FilterParams, n_rotations: int, rng: np.random.Generator
) -> tuple[TranslationParticles, RotationPosterior, np.ndarray]:
    """Particles from candidates ``uvz`` (C, 3) (u, v px, z m) scored against the full codebook of
    ``n_rotations``: marginal weights under a uniform rotation prior (times the depth likelihood), ``n_particles``
    drawn systematically, spread by U(±``jitter``) (C, 3), rotation rows the drawn candidates' posteriors on the
    support that holds their mass (docs/algorithm.md §11.2). Returns (particles, rotations, the candidates'
    normalised weights (C,)). Raises :class:`ScoreError` for NaN/inf similarities."""
    sims, s_max = scores.support_sims, scores.s_max
    c = sims.shape[0]
    topk_only = sims.shape[1] == 0
    if topk_only:
        # Top-k-only reply: the codebook marginal Σ_j L_ij is approximated by its top-k terms (with σ = 0.02
        # the others' likelihoods are negligible). Only the drawn candidates' posteriors are built, on the
        # union of their top-k rotations (a dense C × union matrix cost ~0.1-0.2 s per search).
        sims = scores.top_sims
    log_marg = np.empty(c)
    for lo in range(0, c, _INIT_CHUNK_ROWS):
        rows = slice(lo, min(c, lo + _INIT_CHUNK_ROWS))
        r = similarity_likelihood(sims[rows], s_max, p.likelihood_sigma).sum(axis=1)
        if not np.isfinite(r).all():
            raise ScoreError("support_sims contain NaN/inf or similarities outside [-1, 1]")
        with np.errstate(divide="ignore"):
            log_marg[rows] = np.log(r) - math.log(n_rotations)  # uniform prior over the whole codebook
        dead = np.flatnonzero(r == 0)
        if dead.size:
            log_marg[lo + dead] = _log_domain_rows(sims[lo + dead], None, s_max, p.likelihood_sigma)[0]
    weights = normalise_log_weights(log_marg + _depth_term(scores, p))
    idx = systematic_resample(weights, rng, p.n_particles)
    drawn, inverse = np.unique(idx, return_inverse=True)
    if topk_only:
        support_idx, inverse_k = np.unique(scores.top_idx[drawn], return_inverse=True)
        rows_sims = np.full((drawn.size, support_idx.size), -1.0, dtype=np.float32)  # -1: likelihood 0
        rows_sims[np.arange(drawn.size)[:, None], inverse_k.reshape(drawn.size, -1)] = scores.top_sims[drawn]
    else:
        support_idx = np.arange(sims.shape[1], dtype=np.int32)
        rows_sims = sims[drawn]
    _, post = _log_domain_rows(rows_sims, None, s_max, p.likelihood_sigma)
    counts = np.bincount(inverse, minlength=drawn.size) / idx.size
    full = RotationPosterior(support_idx.astype(np.int32), post.T)
    rotations = full.pruned(counts, p.support_max_size, p.support_min_mass).resampled(inverse)
    spread = rng.uniform(-1.0, 1.0, (idx.size, 3)) * jitter[idx]
    new_uvz = uvz[idx] + spread
    np.clip(new_uvz[:, 2], p.min_depth_m, p.max_depth_m, out=new_uvz[:, 2])
    return TranslationParticles.uniform(new_uvz), rotations, weights


def _depth_agreement(scores: Scores, weights: np.ndarray) -> float | None:
    """The weighted mean depth score (docs/algorithm.md §18.2) of the particles that have one, under their
    updated ``weights`` (N,); None without depth scores or when no particle has one."""
    if scores.depth is None:
        return None
    have = scores.depth >= 0
    mass = float(weights[have].sum())
    if mass <= 0:  # no particle with a score (or none with weight)
        return None
    return float(weights[have] @ scores.depth[have]) / mass


def _depth_term(scores: Scores, p: FilterParams) -> np.ndarray | float:
    """Each particle's depth log-likelihood (docs/algorithm.md §18); 0 without depth scores or with depth off."""
    if scores.depth is None or p.depth_sigma is None:
        return 0.0
    return depth_log_likelihood(scores.depth, p.depth_sigma)


def _started_from_outside(tracker: RBPFTracker) -> None:
    """A start from outside (pose, box): no reference similarity, no find on probation, nothing hidden."""
    tracker.life.start(from_outside=True)
    tracker.lookalikes.clear()


def _same_state(a: tuple, b: tuple) -> bool:
    """Whether two (particles, rotations, confidence, status, frame id) keys are of one filter state."""
    return a[0] is b[0] and a[1] is b[1] and a[2:] == b[2:]


def _act_on(tracker: RBPFTracker, outcomes: tuple[Outcome, ...]) -> bool:
    """What a measured frame (or the verdict on it) means for the track is the lifecycle's call; the filter acts
    on its ``outcomes``. True when one of them lost the track."""
    for outcome in outcomes:
        if outcome is Outcome.CONFIRMED:
            tracker.counters["confirmed_finds"] += 1
        elif outcome is Outcome.REJECTED:  # never looked like the object it was: not it
            tracker.lookalikes.reject(tracker.particles.weights @ tracker.particles.uvz)
            tracker.counters["rejected_finds"] += 1
            tracker._velocity = np.zeros(3)
        elif outcome is Outcome.LOST:
            tracker.counters["losses"] += 1
            tracker._velocity = np.zeros(3)
    return any(o in (Outcome.REJECTED, Outcome.LOST) for o in outcomes)


def estimate_pose(
    particles: TranslationParticles,
    rotations: RotationPosterior | None,
    graph: RotationGraph,
    K: np.ndarray,
    center: np.ndarray,
    p: FilterParams,
    spacing_rad: float,
    confidence: float,
    status: str,
    frame_id: int | None,
    codebook: CodebookView | None = None,
) -> TrackEstimate:
    """The pose estimate of a filter state (docs/algorithm.md §10): the weighted mean translation and its
    covariance, the dominant rotation mode (egocentric) and the rotation covariance about the camera axes, moved
    from the codebook's reference point ``center`` (object frame, m) back to the mesh origin. ``rotations`` None
    (a start from a box, not yet scored): rotation unknown, its variance that of a uniform rotation.
    ``codebook``: the track's, for its ``symmetry`` (turns about a continuous symmetry axis are not ambiguity)."""
    w = particles.weights
    t_all = particles.translations(K)
    t = w @ t_all
    d = t_all - t
    cov = np.zeros((6, 6))
    cov[:3, :3] = (d * w[:, None]).T @ d
    ess = float(1.0 / np.dot(w, w))
    if rotations is None:
        cov[3:, 3:] = np.eye(3) * _UNIFORM_ROTATION_VAR
        return TrackEstimate(
            T_cam_obj=pose_matrix(np.eye(3), t), quaternion=np.array([1.0, 0.0, 0.0, 0.0]), translation=t,
            covariance=cov, confidence=confidence, status=status, modes=np.zeros((0, 4)), mode_masses=np.zeros(0),
            frame_id=frame_id, ess=ess, support_size=0, ambiguity=1.0,
        )
    q_support, mass = graph.quaternions[rotations.support], rotations.weighted(w)
    stats = rotation_statistics(q_support, mass, p.estimate_top_k, p.mode_separation_deg, p.mode_min_mass,
                                p.max_modes, spacing_rad)
    ambiguity = rotation_ambiguity(q_support, mass, stats.mean, p.estimate_top_k, p.mode_separation_deg,
                                   getattr(codebook, "symmetry", None))
    # modes[0] is the dominant mode's mean (the estimate): one batched conversion for all of them.
    R_allo = quaternion_to_matrix(stats.modes)
    R_ego = allocentric_to_egocentric(R_allo, t)
    modes = matrix_to_quaternion(R_ego).reshape(-1, 4)
    R_ray = R_ego[0] @ R_allo[0].T
    cov[3:, 3:] = R_ray @ stats.covariance @ R_ray.T
    cov = 0.5 * (cov + cov.T)
    # Poses are reported in the mesh's own frame: back from the reference point to the mesh origin.
    t_origin = t - R_ego[0] @ center
    return TrackEstimate(
        T_cam_obj=pose_matrix(R_ego[0], t_origin), quaternion=modes[0], translation=t_origin, covariance=cov,
        confidence=confidence, status=status, modes=modes, mode_masses=stats.mode_masses, frame_id=frame_id,
        ess=ess, support_size=rotations.size, ambiguity=ambiguity,
    )


def _checked_pose(T_cam_obj: np.ndarray) -> np.ndarray:
    """``T_cam_obj`` as a (4, 4) float64 rigid pose in front of the camera; ValueError otherwise."""
    T = np.asarray(T_cam_obj, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_cam_obj must be a finite (4, 4) matrix, got shape {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError("T_cam_obj rotation block is not a rotation matrix")
    if t[2] <= 0:
        raise ValueError(f"T_cam_obj translation must be in front of the camera (z > 0), got z={t[2]}")
    return T


def _plan_translations(uvz: np.ndarray, K: np.ndarray) -> np.ndarray:
    """A plan's translations (N, 3) float32 m of candidates or particles ``uvz`` (N, 3) (u px, v px, z m)."""
    return uvz_to_translation(uvz, K).astype(np.float32)


def _checked_graph(graph: RotationGraph, codebook: CodebookView) -> RotationGraph:
    """``graph`` if it has one node per codebook rotation."""
    if graph.size != np.asarray(codebook.quaternions).shape[0]:
        raise ValueError(f"rotation graph has {graph.size} rotations, the codebook {len(codebook.quaternions)}")
    return graph


def _checked_codebook(codebook: CodebookView) -> CodebookView:
    """``codebook`` if its reference view geometry (``d_render_m``, ``f_ref_px``, ``crop_side_px``) is positive."""
    for name in ("d_render_m", "f_ref_px", "crop_side_px"):
        v = getattr(codebook, name, None)
        if not _is_real(v) or v <= 0:
            raise ValueError(f"codebook.{name} must be a positive number, got {v!r}")
    return codebook


def _is_real(v: object) -> bool:
    """A finite real number (Python or numpy scalar), not a bool."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _log_domain_rows(
    sims: np.ndarray, prior: np.ndarray | None, s_max: float, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """(log marginal (n,), posterior (n, S)) of rows ``sims`` (n, S) under ``prior`` (n, S) (None = uniform
    1/S), computed in the log domain (for rows whose likelihoods all underflow)."""
    log_l = log_similarity_likelihood(sims, s_max, sigma)
    if prior is None:
        log_joint = log_l - math.log(sims.shape[1])
    else:
        with np.errstate(divide="ignore"):
            log_joint = log_l + np.log(prior)
    top = log_joint.max(axis=1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    e = np.exp(log_joint - top)
    total = e.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        log_marg = (top + np.log(total))[:, 0]
    post = e / np.where(total > 0, total, 1.0)
    return log_marg, post
