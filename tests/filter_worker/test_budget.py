"""The adaptive compute budget (docs/algorithm.md §16), driven with made-up round trips: pure, no clock."""

from __future__ import annotations

import pytest

from rbpose.filter_worker.budget import ParticleBudget

PERIOD = 1 / 30


def settled(budget: ParticleBudget, fixed_s: float, per_roi_s: float, frames: int = 40) -> list[int]:
    """Choose, then observe the round trip the choice would take on a worker of ``fixed_s + per_roi_s · n``."""
    counts = []
    for _ in range(frames):
        budget.observe_period(PERIOD)
        n = budget.choose().n_particles
        counts.append(n)
        budget.observe_reply(n, fixed_s + per_roi_s * n, per_roi_s * n)
    return counts


def test_off_or_unmeasured_scores_the_configured_count():
    off = ParticleBudget(None, 25, 100)
    assert settled(off, 0.005, 0.004) == [100] * 40
    fresh = ParticleBudget(0.8, 25, 100)
    assert fresh.choose().n_particles == 100 and fresh.choose().target_ms == 0.0  # nothing measured yet


def test_the_count_settles_where_the_round_trip_fits_the_period():
    b = ParticleBudget(0.8, 25, 100)
    counts = settled(b, fixed_s=0.006, per_roi_s=0.0004)
    fit = int((0.8 * PERIOD - 0.006) / 0.0004)  # 51
    assert counts[-10:] == [fit] * 10
    # one step at a time: never below ×0.75 of the previous count
    assert all(n >= int(prev * 0.75) for prev, n in zip(counts, counts[1:], strict=False))
    choice = b.choose()
    assert choice.target_ms == pytest.approx(0.8 * PERIOD * 1e3, rel=1e-6)
    assert choice.predicted_ms <= choice.target_ms + 1e-9


def test_a_fast_worker_keeps_every_particle_and_a_slow_one_stops_at_the_floor():
    assert settled(ParticleBudget(0.8, 25, 100), 0.004, 0.0001)[-1] == 100
    assert settled(ParticleBudget(0.8, 25, 100), 0.010, 0.002)[-1] == 25  # 25 RoIs take 60 ms: frames are skipped
    # it grows back when the machine gets faster
    b = ParticleBudget(0.8, 25, 100)
    settled(b, 0.010, 0.002)
    assert settled(b, 0.004, 0.0001, frames=60)[-1] == 100


def test_tracks_sharing_a_worker_settle_on_fair_shares_without_talking():
    """k tracks batched on one worker: each sees the whole batch's time in its round trip."""
    fixed, per = 0.004, 0.0002
    tracks = [ParticleBudget(0.8, 10, 100) for _ in range(3)]
    for _ in range(80):
        counts = []
        for t in tracks:
            t.observe_period(PERIOD)
            counts.append(t.choose().n_particles)
        batch = per * sum(counts)
        for t, n in zip(tracks, counts, strict=True):
            t.observe_reply(n, fixed + batch, batch)
    share = (0.8 * PERIOD - fixed) / (3 * per)  # 38
    assert all(abs(t.n - share) <= 0.1 * share for t in tracks), [t.n for t in tracks]


def test_the_period_ignores_gaps_and_bad_values():
    b = ParticleBudget(0.8, 25, 100)
    for _ in range(20):
        b.observe_period(PERIOD)
    b.observe_period(3 * PERIOD)  # a dropped frame, a pause
    b.observe_period(float("nan"))
    b.observe_period(-1.0)
    assert b.period_s == pytest.approx(PERIOD)
    b.observe_reply(0, 0.02, 0.01)
    b.observe_reply(10, float("inf"), 0.01)
    assert b.per_roi_s is None  # nothing usable observed
    b.observe_reply(10, 0.02, None)  # a worker that says nothing of its compute: all of it scales with n
    assert b.per_roi_s == pytest.approx(0.002) and b.fixed_s == 0.0


@pytest.mark.parametrize("args", [(0.0, 25, 100), (5.0, 25, 100), (0.8, 0, 100), (0.8, 50, 40)])
def test_bad_settings_are_refused(args):
    with pytest.raises(ValueError):
        ParticleBudget(*args)


def test_a_request_given_up_as_late_shrinks_the_next_count_and_a_wait_shorter_than_predicted_changes_nothing():
    fresh = ParticleBudget(0.8, 25, 100)
    fresh.observe_period(PERIOD)
    fresh.observe_late(100, 0.30)  # nothing measured yet: at least 3 ms per RoI
    assert fresh.choose().n_particles == 75  # one step down, not the full count again
    b = ParticleBudget(0.8, 25, 100)
    settled(b, fixed_s=0.006, per_roi_s=0.0004)
    before = (b.per_roi_s, b.fixed_s)
    b.observe_late(51, 0.010)  # the model already predicts more than this wait: no news
    assert (b.per_roi_s, b.fixed_s) == before
    b.observe_late(51, float("nan"))
    b.observe_late(0, 1.0)
    assert (b.per_roi_s, b.fixed_s) == before


def test_a_slow_camera_does_not_license_round_trips_the_filter_would_give_up():
    """A 2 Hz camera (or one that waits for the poses) and a worker of 10 ms + 4 ms per RoI: 100 particles
    (410 ms) fit 0.8 × 500 ms, but the filter gives a reply up after 250 ms, so the count must fit that."""
    def run(limit):
        b = ParticleBudget(0.8, 25, 100)
        for _ in range(40):
            b.observe_period(0.5)
            n = b.choose(limit).n_particles
            b.observe_reply(n, 0.010 + 0.004 * n, 0.004 * n)
        return n
    assert run(None) == 97  # (0.4 − 0.01) / 0.004
    assert run(0.25) == int((0.8 * 0.25 - 0.010) / 0.004)  # 47: under the limit, with the same headroom
