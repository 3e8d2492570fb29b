"""The life of a track, in one place: an explicit state machine (docs/algorithm.md §11).

The filter (:class:`rbpose.filter_worker.rbpf.RBPFTracker`) measures; this machine decides what a measurement
means for the track. Its states (:class:`Phase`):

- ``EMPTY``: not started (no pose, no box); a global search is all it can do;
- ``INITIALISING``: started from a pose or a box, or re-initialised from a search find, not yet measured;
- ``TRACKING``: measured at least once since the start;
- ``LOST``: ``lost_after_frames`` bad frames in a row, ``doubt_lost_frames`` doubted ones (measured, never `ok`:
  :meth:`Lifecycle.doubted`; ``find_ok_frames`` for a find not yet `ok`), or a rejected find: predicted, not
  scored, searched every ``search_interval_frames`` frames.

A find of a global search while the track has a reference level (the running mean of its confident frames) is
on **probation** for ``confirm_frames`` measured frames: it must score at least ``reference − confirm_margin``
once, or it is rejected as a lookalike (the track is lost again and the caller hides the region). Probation is
a countdown beside the phase (a find is refined as ``INITIALISING`` and measured as ``TRACKING`` while on it);
its status is ``initialising`` throughout.

Every measured frame is classified into one :class:`Event` and the next phase looked up in :data:`TRANSITIONS`,
the one table of the track's life; :meth:`Lifecycle.measured` returns what the filter must do about it
(:class:`Outcome` s). The machine is pure and tested alone (``tests/filter_worker/test_lifecycle.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from .params import FilterParams

__all__ = ["Event", "Lifecycle", "Outcome", "Phase", "TrackLevel", "TRANSITIONS", "too_ambiguous"]


class Phase(Enum):
    """Where a track is in its life (module docstring)."""

    EMPTY = "empty"
    INITIALISING = "initialising"
    TRACKING = "tracking"
    LOST = "lost"


class Event(Enum):
    """What happened to a track."""

    START = "start"  # started (or restarted) from a pose, a box, or a search find
    CONFIDENT = "confident"  # a measured frame at or above the confidence threshold, or held by its depth
    BAD = "bad"  # a measured frame below it, fewer than lost_after_frames in a row
    BAD_LIMIT = "bad_limit"  # the lost_after_frames-th bad frame in a row
    REJECTED = "rejected"  # the last frame of a probation that never reached the reference level
    DOUBT_LIMIT = "doubt_limit"  # the doubt_lost_frames-th (a find never `ok`: find_ok_frames-th) doubted frame


class Outcome(Enum):
    """What the filter must do after a measured frame."""

    CONFIRMED = "confirmed"  # a find on probation scored the reference level: it is the object
    REJECTED = "rejected"  # a find on probation never did: a lookalike (hide its region); the track is lost
    LOST = "lost"  # too many bad frames: the track is lost (stop its motion, search at once)


#: (phase, event) -> next phase: the one table of the track's life. Lost tracks are not measured (only a search
#: find, i.e. a START, brings them back); an EMPTY track is only ever started.
TRANSITIONS: dict[tuple[Phase, Event], Phase] = {
    **{(p, Event.START): Phase.INITIALISING for p in Phase},
    (Phase.INITIALISING, Event.CONFIDENT): Phase.TRACKING,
    (Phase.INITIALISING, Event.BAD): Phase.TRACKING,
    (Phase.INITIALISING, Event.BAD_LIMIT): Phase.LOST,
    (Phase.INITIALISING, Event.REJECTED): Phase.LOST,
    (Phase.TRACKING, Event.CONFIDENT): Phase.TRACKING,
    (Phase.TRACKING, Event.BAD): Phase.TRACKING,
    (Phase.TRACKING, Event.BAD_LIMIT): Phase.LOST,
    (Phase.TRACKING, Event.REJECTED): Phase.LOST,
    (Phase.INITIALISING, Event.DOUBT_LIMIT): Phase.LOST,
    (Phase.TRACKING, Event.DOUBT_LIMIT): Phase.LOST,
}


@dataclass
class TrackLevel:
    """The similarity this track's confirmed frames score, and whether a frame stays within ``margin`` of it
    (docs/algorithm.md §11.1, the relative `ok` rule). Pure; the status is its only user, so it changes no pose.

    The fast encoder's similarity level depends on the scene (0.89 for a right track in one plain scene, 0.97 in
    another) while a track that slides onto a lookalike drops within its own scene (0.97 → 0.91). A frame that
    passed the absolute thresholds *confirms* when it scores at least ``value − margin``; the level follows the
    confirming frames with weight ``follow`` (an average) and the others with weight ``decay`` (0: a level is
    never lowered by frames that do not reach it). ``margin`` None: no relative rule, every frame confirms.
    """

    margin: float | None = None
    follow: float = 0.05
    decay: float = 0.0
    value: float | None = None  # None until the first frame judged

    def judge(self, confidence: float) -> bool:
        """Whether a frame of best similarity ``confidence`` (that passed the absolute thresholds) confirms the
        track's level; updates the level with it."""
        c = float(confidence)
        if self.margin is None:
            return True
        if self.value is None:
            self.value = c
            return True
        if c >= self.value - self.margin:
            self.value += self.follow * (c - self.value)
            return True
        self.value += self.decay * (c - self.value)
        return False

    def reset(self) -> None:
        self.value = None


@dataclass
class Lifecycle:
    """The state of one track's life and the counters its transitions read (``params``: the thresholds)."""

    params: FilterParams
    phase: Phase = Phase.EMPTY
    bad_frames: int = 0  # measured frames below the confidence threshold in a row
    doubted_frames: int = 0  # measured frames in a row published without `ok` for a doubt of the pose
    unconfirmed_find: bool = False  # a search find not yet published `ok` (find_ok_frames)
    probation_left: int = 0  # measured frames a find has left to reach ``reference - confirm_margin``
    reference: float | None = None  # running mean of the confident frames' similarity (the track's level)
    frames_since_search: int = 0  # predicted frames since the last global search, while lost
    measured_last: bool = False  # whether the last frame was measured (ok) or only predicted (stale)
    confidence: float = 0.0  # the last measured frame's best similarity
    confirmed: bool = False  # whether the last measured frame confirmed the pose (its status is `ok`)
    depth_agreement: float | None = None  # the last measured frame's (docs/algorithm.md §18.2); None: no depth
    level: TrackLevel | None = None  # the relative `ok` rule's state (from the params when None)

    def __post_init__(self) -> None:
        if self.level is None:
            p = self.params
            self.level = TrackLevel(p.ok_margin, p.ok_level_follow, p.ok_level_decay)

    # -- what the track shows ------------------------------------------------------------------------------
    @property
    def status(self) -> str:
        """``initialising`` | ``ok`` | ``stale`` | ``lost`` (a find on probation is not a track yet). ``ok`` only
        for a frame whose own measurement confirms the pose (scored at or above the confidence threshold and the
        ``ok_threshold``, and within ``ok_margin`` of the track's level when that is set); a frame only
        predicted, or measured below them, is ``stale``: a consumer must not act on it."""
        if self.phase in (Phase.EMPTY, Phase.INITIALISING) or self.probation_left > 0:
            return "initialising"
        if self.phase is Phase.LOST:
            return "lost"
        return "ok" if self.measured_last and self.confirmed else "stale"

    def _passes_thresholds(self) -> bool:
        """Whether the last measured frame, in the phase it led to, passes the absolute thresholds of `ok`."""
        p = self.params
        needed = p.confidence_threshold if p.ok_threshold is None else max(p.confidence_threshold, p.ok_threshold)
        return self.phase is Phase.TRACKING and self.probation_left == 0 and self.confidence >= needed

    @property
    def search_due(self) -> bool:
        """Whether a global search should run now: the track never started, or it is lost and
        ``search_interval_frames`` predicted frames passed since the last search."""
        if self.phase is Phase.EMPTY:
            return True
        return self.phase is Phase.LOST and self.frames_since_search >= self.params.search_interval_frames

    @property
    def lost(self) -> bool:
        return self.phase is Phase.LOST

    # -- events --------------------------------------------------------------------------------------------
    def _go(self, event: Event) -> None:
        self.phase = TRANSITIONS[(self.phase, event)]

    def start(self, *, from_outside: bool) -> None:
        """Started from particles: a pose or a box (``from_outside``: no reference level, nothing on probation),
        or a search find / its refinement (the reference and the probation are kept)."""
        self._go(Event.START)
        self.bad_frames = 0
        self.doubted_frames = 0
        self.measured_last = False
        if from_outside:
            self.unconfirmed_find = False
            self.reference = None
            self.probation_left = 0
            self.level.reset()

    def found(self) -> None:
        """A global search found a candidate: on probation if the track has a reference level to meet, and
        unconfirmed until its first `ok` frame (:meth:`doubted`)."""
        self.unconfirmed_find = True
        if self.reference is not None and self.params.confirm_frames > 0:
            self.probation_left = self.params.confirm_frames  # the reference stays fixed meanwhile

    def searched(self) -> None:
        self.frames_since_search = 0

    def predicted(self) -> None:
        """A frame predicted (measured or not yet): counts towards the next search while lost."""
        self.measured_last = False
        if self.phase is Phase.LOST:
            self.frames_since_search += 1

    def refuted_by_depth(self, depth_agreement: float | None, find: bool = False) -> bool:
        """Whether a frame's depth agreement (None: no depth) says the object is not where the colour puts it:
        below ``depth_ok_min`` — for a search ``find``, whose coarse grid agrees less even when right, below
        ``find_depth_min`` (docs/algorithm.md §18.2, §18.5)."""
        floor = self.params.find_depth_min if find else self.params.depth_ok_min
        return depth_agreement is not None and floor is not None and depth_agreement < floor

    def measured(self, confidence: float, depth_agreement: float | None = None) -> tuple[Outcome, ...]:
        """A measured frame of best similarity ``confidence``: classify it, take the transition, and say what
        the filter must do about it (none, one, or CONFIRMED then LOST: a find confirmed on a bad frame that
        was the last one allowed). Then judge whether the frame is reported `ok` (:attr:`status`).

        ``depth_agreement``: the frame's weighted depth score (docs/algorithm.md §18.2), None without depth. Below
        ``depth_ok_min`` the frame is a bad one whatever its similarity: the object is not where the colour
        says (a lookalike, a slide onto the background or an occluder), so it is neither `ok` nor counted as
        confident, and enough such frames lose the track. At or above ``depth_hold_min`` the depth *holds* the
        track: the frame is not a bad one whatever its similarity (the colour may be washed out by the light), and
        a find on probation is confirmed; it is still `ok` only when the colour says so."""
        p = self.params
        self.depth_agreement = depth_agreement
        depth_bad = self.refuted_by_depth(depth_agreement)
        hold = p.depth_hold_min
        depth_holds = depth_agreement is not None and hold is not None and depth_agreement >= hold
        outcomes = self._transition(confidence, depth_bad, depth_holds)
        self.confirmed = not depth_bad and self._passes_thresholds() and self.level.judge(self.confidence)
        return outcomes

    def doubted(self, doubt: bool) -> tuple[Outcome, ...]:
        """The verdict the publisher gave a measured frame: ``doubt`` when it was not published `ok` for a reason
        that doubts the pose (``params.doubt_lost_frames``), False when it was `ok`. The ``doubt_lost_frames``-th
        doubted frame in a row loses the track (searched at once, nothing hidden): a track that cannot be
        confirmed any more must look again rather than stay `stale` for good. A search find that has not been
        `ok` once loses it sooner, at the ``find_ok_frames``-th."""
        p = self.params
        if self.phase not in (Phase.INITIALISING, Phase.TRACKING):
            return ()
        self.doubted_frames = self.doubted_frames + 1 if doubt else 0
        self.unconfirmed_find = self.unconfirmed_find and doubt
        limits = [p.doubt_lost_frames, p.find_ok_frames if self.unconfirmed_find else None]
        if not any(n is not None and self.doubted_frames >= n for n in limits):
            return ()
        self.doubted_frames, self.unconfirmed_find = 0, False
        self._go(Event.DOUBT_LIMIT)
        self.frames_since_search = p.search_interval_frames
        return (Outcome.LOST,)

    def _transition(self, confidence: float, depth_bad: bool = False, depth_holds: bool = False
                    ) -> tuple[Outcome, ...]:
        p = self.params
        self.confidence = float(confidence)
        self.measured_last = True
        confident = confidence >= p.confidence_threshold and not depth_bad
        outcomes: tuple[Outcome, ...] = ()
        if self.probation_left > 0:
            if (confidence >= self.reference - p.confirm_margin and not depth_bad) or depth_holds:
                self.probation_left = 0
                outcomes = (Outcome.CONFIRMED,)
            else:
                self.probation_left -= 1
                if self.probation_left == 0:  # never looked like the object it was: not it
                    self._go(Event.REJECTED)
                    self.frames_since_search = p.search_interval_frames  # search again at once
                    return (Outcome.REJECTED,)
        elif self.phase is Phase.TRACKING and confident:
            ref = self.reference
            self.reference = float(confidence) if ref is None else 0.9 * ref + 0.1 * float(confidence)
        if confident or depth_holds:
            self.bad_frames = 0
            self._go(Event.CONFIDENT)
            return outcomes
        self.bad_frames += 1
        if self.bad_frames >= p.lost_after_frames and self.phase in (Phase.INITIALISING, Phase.TRACKING):
            self._go(Event.BAD_LIMIT)
            self.frames_since_search = p.search_interval_frames  # search at once
            return (*outcomes, Outcome.LOST)
        self._go(Event.BAD)
        return outcomes


def too_ambiguous(ambiguity: float, params: FilterParams) -> bool:
    """Whether a pose whose rotation posterior holds ``ambiguity`` (0..1) of its mass far from the reported
    rotation (:func:`~rbpose.filter_worker.rotation.rotation_ambiguity`) may not be published `ok`
    (docs/algorithm.md §10.2): above ``ok_max_ambiguity``; False when that is None."""
    return params.ok_max_ambiguity is not None and ambiguity > params.ok_max_ambiguity
