"""The track's life as a state machine, alone: no filter, no scores, only confidences."""

from __future__ import annotations

import pytest

from rbpose.filter_worker.lifecycle import TRANSITIONS, Event, Lifecycle, Outcome, Phase, TrackLevel, too_ambiguous
from rbpose.filter_worker.params import FilterParams

# confidence_threshold 0.85, lost_after_frames 5, confirm_frames 5, confirm_margin 0.03; the relative `ok` rule off
# (tested on its own below, with ok_margin set)
P = FilterParams(ok_margin=None)
GOOD, BAD = 0.97, 0.5


def started() -> Lifecycle:
    life = Lifecycle(P)
    life.start(from_outside=True)
    return life


def test_every_phase_can_be_started_and_lost_tracks_are_never_measured():
    assert {p for p, e in TRANSITIONS if e is Event.START} == set(Phase)
    assert not any(p is Phase.LOST and e is not Event.START for p, e in TRANSITIONS)
    assert not any(p is Phase.EMPTY and e is not Event.START for p, e in TRANSITIONS)


def test_empty_searches_then_a_start_initialises():
    life = Lifecycle(P)
    assert life.phase is Phase.EMPTY and life.search_due and life.status == "initialising"
    life.start(from_outside=True)
    assert life.phase is Phase.INITIALISING and not life.search_due and life.status == "initialising"
    assert life.measured(GOOD) == ()
    assert life.phase is Phase.TRACKING and life.status == "ok"
    life.predicted()
    assert life.status == "stale"


def test_bad_frames_in_a_row_lose_the_track_and_ask_for_a_search_at_once():
    life = started()
    life.measured(GOOD)
    for _ in range(P.lost_after_frames - 1):
        assert life.measured(BAD) == () and life.phase is Phase.TRACKING
        assert life.status == "stale"  # measured, but not confirmed: never "ok" below the threshold
    life.measured(GOOD)  # one good frame resets the count
    assert life.bad_frames == 0
    outcomes = [life.measured(BAD) for _ in range(P.lost_after_frames)]
    assert outcomes[-1] == (Outcome.LOST,) and set(outcomes[:-1]) == {()}
    assert life.phase is Phase.LOST and life.status == "lost" and life.search_due
    life.searched()
    assert not life.search_due
    for _ in range(P.search_interval_frames):
        life.predicted()
    assert life.search_due


def test_doubted_frames_in_a_row_lose_the_track_and_an_ok_frame_or_a_start_resets_the_count():
    params = FilterParams(ok_margin=None, doubt_lost_frames=4)
    life = Lifecycle(params)
    life.start(from_outside=True)
    assert life.doubted(True) == ()  # not measured yet: still counted (INITIALISING)
    for _ in range(2):
        life.measured(GOOD)
        assert life.doubted(True) == ()
    life.measured(GOOD)
    assert life.doubted(False) == () and life.doubted_frames == 0  # an `ok` frame: the count starts again
    for _ in range(3):
        life.measured(GOOD)
        assert life.doubted(True) == ()
    life.measured(GOOD)
    assert life.doubted(True) == (Outcome.LOST,)
    assert life.phase is Phase.LOST and life.status == "lost" and life.search_due
    assert life.doubted(True) == ()  # lost: nothing more to doubt
    life.start(from_outside=False)
    assert life.doubted_frames == 0 and life.phase is Phase.INITIALISING
    never = Lifecycle(FilterParams(ok_margin=None, doubt_lost_frames=None))
    never.start(from_outside=True)
    for _ in range(100):
        never.measured(GOOD)
        assert never.doubted(True) == ()
    assert never.phase is Phase.TRACKING


def test_a_find_never_ok_within_find_ok_frames_is_lost_and_one_ok_frame_leaves_it_to_the_doubt_rule():
    params = FilterParams(ok_margin=None, doubt_lost_frames=10, find_ok_frames=3, confirm_frames=0)
    life = Lifecycle(params)
    life.start(from_outside=True)
    life.measured(GOOD)
    for _ in range(5):  # started from outside: no find to reject, the doubt rule's count goes on
        assert life.doubted(True) == ()
    life.start(from_outside=False)  # a search find
    life.found()
    for _ in range(2):
        life.measured(GOOD)
        assert life.doubted(True) == ()
    life.measured(GOOD)
    assert life.doubted(True) == (Outcome.LOST,)  # searched again at once; nothing hidden (rbpf._act_on)
    assert life.phase is Phase.LOST and life.search_due and not life.unconfirmed_find
    life.start(from_outside=False)
    life.found()
    life.measured(GOOD)
    assert life.doubted(False) == ()  # `ok` once: the find is the object
    for _ in range(9):
        life.measured(GOOD)
        assert life.doubted(True) == ()
    life.measured(GOOD)
    assert life.doubted(True) == (Outcome.LOST,)  # the doubt rule's limit, a plain loss
    off = Lifecycle(params.override(find_ok_frames=None))
    off.start(from_outside=False)
    off.found()
    for _ in range(9):
        off.measured(GOOD)
        assert off.doubted(True) == ()
    off.measured(GOOD)
    assert off.doubted(True) == (Outcome.LOST,)


def test_the_reference_level_is_a_running_mean_of_confident_frames():
    life = started()
    life.measured(0.90)  # the first measurement moves INITIALISING -> TRACKING without setting the level
    assert life.reference is None
    life.measured(0.90)
    life.measured(1.00)
    life.measured(0.60)  # not confident: not in the level
    assert life.reference == pytest.approx(0.9 * 0.90 + 0.1 * 1.00)


def test_a_find_on_probation_is_confirmed_when_it_scores_the_old_level():
    life = started()
    for c in (0.98, 0.98, 0.98):
        life.measured(c)
    life.start(from_outside=False)  # a search find: the level and the probation survive the restart
    life.found()
    assert life.probation_left == P.confirm_frames and life.status == "initialising"
    assert life.measured(0.90) == ()  # confident, but below 0.98 - 0.03
    assert life.status == "initialising"
    assert life.measured(0.96) == (Outcome.CONFIRMED,)
    assert life.probation_left == 0 and life.status == "ok"


def test_a_find_that_never_scores_the_old_level_is_rejected():
    life = started()
    for c in (0.98, 0.98, 0.98):
        life.measured(c)
    life.start(from_outside=False)
    life.found()
    outcomes = [life.measured(0.90) for _ in range(P.confirm_frames)]
    assert outcomes[-1] == (Outcome.REJECTED,) and life.phase is Phase.LOST and life.search_due


def test_a_start_from_outside_forgets_the_level_and_the_probation():
    life = started()
    for c in (0.98, 0.98):
        life.measured(c)
    life.found()
    life.start(from_outside=True)
    assert life.reference is None and life.probation_left == 0
    life.found()  # no level to meet: no probation
    assert life.probation_left == 0


def test_a_find_confirmed_on_the_last_bad_frame_allowed_is_confirmed_and_lost():
    life = started()
    for c in (0.98, 0.98, 0.98):
        life.measured(c)
    life.start(from_outside=False)
    life.found()
    for _ in range(P.lost_after_frames - 1):
        life.measured(0.30)  # bad, below the level: probation counts down, bad frames count up
    # confirm_frames == lost_after_frames: one frame of probation left; 0.955 meets 0.98 - 0.03, yet is bad
    # for a threshold of 0.96
    strict = Lifecycle(P.override(confidence_threshold=0.96), phase=life.phase, bad_frames=life.bad_frames,
                       probation_left=life.probation_left, reference=life.reference)
    assert strict.measured(0.955) == (Outcome.CONFIRMED, Outcome.LOST) and strict.lost


def test_the_ok_threshold_changes_what_is_reported_not_the_life_of_the_track():
    plain, strict = started(), Lifecycle(P.override(ok_threshold=0.93))
    strict.start(from_outside=True)
    for c in (0.97, 0.90, 0.90, 0.97, 0.80, 0.80, 0.80, 0.80, 0.80):
        out_plain, out_strict = plain.measured(c), strict.measured(c)
        assert out_plain == out_strict and plain.phase is strict.phase and plain.bad_frames == strict.bad_frames
        assert plain.status == ("ok" if c >= 0.85 else "stale" if not plain.lost else "lost")
        assert strict.status == ("ok" if c >= 0.93 else "stale" if not strict.lost else "lost")
    assert strict.lost
    # An ok_threshold below the confidence threshold cannot make a bad frame ok.
    low = Lifecycle(P.override(ok_threshold=0.5))
    low.start(from_outside=True)
    low.measured(0.8)
    assert low.status == "stale"


def test_the_relative_rule_reports_a_drop_below_the_tracks_level_stale_and_changes_nothing_else():
    plain, rel = started(), Lifecycle(P.override(ok_margin=0.02))
    rel.start(from_outside=True)
    seq = [0.97] * 10 + [0.91] * 10 + [0.965] * 3 + [0.80] * 5
    statuses = []
    for c in seq:
        assert plain.measured(c) == rel.measured(c)
        assert plain.phase is rel.phase and plain.bad_frames == rel.bad_frames and plain.reference == rel.reference
        statuses.append(rel.status)
    # first frame INITIALISING -> TRACKING is ok; the drop to 0.91 (below 0.97 - 0.02) is stale though above
    # the confidence threshold; back at the level it is ok again; the bad frames end in lost as without the rule
    assert statuses[1:10] == ["ok"] * 9 and statuses[10:20] == ["stale"] * 10
    assert statuses[20:23] == ["ok"] * 3 and rel.lost and plain.lost
    # a level is the track's own: a dim track scoring 0.89 throughout stays ok
    dim = Lifecycle(P.override(ok_margin=0.02))  # (the default rule, FilterParams().ok_margin, is 0.025)
    dim.start(from_outside=True)
    for _ in range(20):
        dim.measured(0.89)
    assert dim.status == "ok"
    # a start from outside forgets the level
    rel.start(from_outside=True)
    rel.measured(0.89)
    rel.measured(0.89)
    assert rel.status == "ok"


def test_the_level_follows_confirming_frames_and_decays_towards_the_others():
    level = TrackLevel(margin=0.02, follow=0.5, decay=0.0)
    assert level.judge(0.96) and level.value == 0.96
    assert level.judge(0.95) and level.value == pytest.approx(0.955)
    assert not level.judge(0.90) and level.value == pytest.approx(0.955)  # decay 0: never lowered by it
    decaying = TrackLevel(margin=0.02, follow=0.5, decay=0.5)
    decaying.judge(0.96)
    assert not decaying.judge(0.90) and decaying.value == pytest.approx(0.93)
    assert decaying.judge(0.91)  # the level came down to it
    assert TrackLevel(margin=None).judge(0.1)


def test_the_relative_rule_is_the_default():
    life = Lifecycle(FilterParams())
    life.start(from_outside=True)
    for c in (0.97,) * 10:
        life.measured(c)
    assert life.status == "ok"
    life.measured(0.92)  # above the confidence threshold, below the track's level − ok_margin
    assert life.status == "stale" and not life.lost


def test_a_frame_whose_depth_disagrees_is_bad_whatever_its_similarity():
    """depth_ok_min (docs/algorithm.md §18.2): a frame with a good similarity but a depth agreement below the
    floor is `stale`, leaves the level alone and counts towards loss; without depth (None) nothing changes."""
    p = P.override(depth_ok_min=0.5)
    assert FilterParams().depth_ok_min is not None  # on by default
    life = Lifecycle(p)
    life.start(from_outside=True)
    life.measured(GOOD, 0.9)
    life.measured(GOOD, None)
    assert life.status == "ok" and life.reference == pytest.approx(GOOD)
    outcomes = ()
    for _ in range(p.lost_after_frames):
        assert life.status != "lost"
        outcomes = life.measured(0.99, 0.3)
        assert life.status in ("stale", "lost")
    assert outcomes == (Outcome.LOST,) and life.status == "lost"
    assert life.reference == pytest.approx(GOOD)
    off = Lifecycle(P.override(depth_ok_min=None))
    off.start(from_outside=True)
    off.measured(GOOD, 0.0)
    assert off.status == "ok"  # depth_ok_min None: the depth agreement plays no part


def test_a_frame_whose_depth_agrees_holds_the_track_but_is_ok_only_by_its_colour():
    """depth_hold_min (docs/algorithm.md §18.2): frames whose colour is washed out (similarity below the
    confidence threshold) but whose depth agrees keep the track alive — `stale`, never `ok`, the level left
    alone; the same frames without depth lose it."""
    p = P.override(depth_ok_min=0.55, depth_hold_min=0.7)
    assert FilterParams().depth_hold_min is not None  # on by default
    held, plain = Lifecycle(p), Lifecycle(p)
    for life in (held, plain):
        life.start(from_outside=True)
        life.measured(GOOD, 0.9)
        life.measured(GOOD, 0.9)
    for _ in range(3 * p.lost_after_frames):
        assert held.measured(BAD, 0.8) == ()
        assert held.status == "stale" and held.phase is Phase.TRACKING
        if not plain.lost:  # lost tracks are not measured
            plain.measured(BAD, None)
    assert plain.lost
    assert held.reference == pytest.approx(GOOD)
    held.measured(GOOD, 0.8)
    assert held.status == "ok"
    # Between the floors the depth neither holds nor condemns: the colour decides, as without depth.
    middle = Lifecycle(p)
    middle.start(from_outside=True)
    middle.measured(GOOD, 0.65)
    assert middle.status == "ok"
    outcomes = [middle.measured(BAD, 0.65) for _ in range(p.lost_after_frames)]
    assert outcomes[-1] == (Outcome.LOST,)


def test_a_find_on_probation_is_confirmed_by_its_depth_and_refused_by_it():
    """A find whose colour never reaches the old level (the light changed) is confirmed when its depth agrees
    (≥ depth_hold_min); a find whose colour reaches the level but whose depth disagrees (< depth_ok_min) is not."""
    p = P.override(depth_ok_min=0.55, depth_hold_min=0.7)

    def on_probation() -> Lifecycle:
        life = Lifecycle(p)
        life.start(from_outside=True)
        for _ in range(3):
            life.measured(0.98, 0.9)
        life.start(from_outside=False)
        life.found()
        assert life.probation_left == p.confirm_frames
        return life

    dim = on_probation()
    assert dim.measured(0.86, 0.85) == (Outcome.CONFIRMED,)
    assert dim.probation_left == 0
    flat = on_probation()
    outcomes = [flat.measured(0.98, 0.4) for _ in range(p.confirm_frames)]
    assert Outcome.CONFIRMED not in [o for out in outcomes for o in out]
    assert outcomes[-1] == (Outcome.REJECTED,) and flat.lost


def test_a_search_find_is_refuted_below_its_own_lower_floor():
    """A coarse search find agrees less with the depth than a tracked frame even when right, so finds have their
    own floor (find_depth_min, below depth_ok_min); without depth nothing is refuted."""
    p = P.override(depth_ok_min=0.55, find_depth_min=0.48)
    life = Lifecycle(p)
    assert life.refuted_by_depth(0.5) and not life.refuted_by_depth(0.5, find=True)
    assert life.refuted_by_depth(0.4, find=True)
    assert not life.refuted_by_depth(None) and not life.refuted_by_depth(None, find=True)
    assert not Lifecycle(p.override(find_depth_min=None)).refuted_by_depth(0.0, find=True)



def test_too_ambiguous_above_the_bound_and_never_when_off():
    p = FilterParams(ok_max_ambiguity=0.2)
    assert not too_ambiguous(0.0, p) and not too_ambiguous(0.2, p) and too_ambiguous(0.21, p)
    assert not too_ambiguous(1.0, FilterParams(ok_max_ambiguity=None))
