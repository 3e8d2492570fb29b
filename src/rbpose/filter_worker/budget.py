"""The adaptive compute budget: how many particles a track scores on its next frame (docs/algorithm.md §16).

A track's pose period is the round trip of its scoring request (one in flight) or the camera period, whichever
is longer. On a machine too slow for the configured particle count the poses come late and frames are skipped
at random; a real-time tracker should instead keep its rate and lose a little accuracy. So each track keeps a
model of its own round trip

    rtt(n) ≈ fixed_s + per_roi_s · n        (n: RoIs of the request, s: seconds)

learned from its replies — ``per_roi_s`` from the worker's reported compute time (crop + encode + compare)
divided by n, ``fixed_s`` = measured round trip − ``per_roi_s`` · n (the bus, the queue, the refinement,
decoding) — both smoothed, and picks for the next frame the largest n whose predicted round trip fits
``fraction`` × the camera period, between a floor and the configured count. Tracks sharing a worker need not
talk: the worker's batch time is in every member's ``per_roi_s``, so each track's share settles at
``(fraction · period − fixed) / (k · b)`` for k tracks of b seconds per RoI (the fixed point of k independent
choices). A change is limited per frame (×0.75 … ×1.25) so the control does not oscillate with the noise of
one round trip. Pure: the caller gives it the measurements (tests drive it with made-up round trips).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["ParticleBudget", "BudgetChoice"]

SMOOTHING = 0.2  # weight of a new measurement in the running estimates
MAX_STEP_UP = 1.25  # the particle count grows by at most this factor per frame ...
MAX_STEP_DOWN = 0.75  # ... and shrinks by at most this one


@dataclass(frozen=True)
class BudgetChoice:
    """The budget's answer for one frame: ``n_particles`` and why — ``target_ms`` (the round trip it aims at,
    ``fraction`` × camera period) and ``predicted_ms`` (its model's round trip for that count); both 0 when the
    budget is off or has not measured anything yet."""

    n_particles: int
    target_ms: float = 0.0
    predicted_ms: float = 0.0


class ParticleBudget:
    """One track's budget. ``fraction``: of the camera period a round trip may take (None: off, always
    ``n_max``); ``n_min``/``n_max``: the floor and the configured count."""

    def __init__(self, fraction: float | None, n_min: int, n_max: int) -> None:
        if fraction is not None and not (0.0 < fraction <= 4.0):
            raise ValueError(f"budget fraction must be in (0, 4] or None, got {fraction!r}")
        if not (1 <= n_min <= n_max):
            raise ValueError(f"need 1 <= n_min <= n_max, got {n_min}, {n_max}")
        self.fraction, self.n_min, self.n_max = fraction, n_min, n_max
        self.per_roi_s: float | None = None
        self.fixed_s: float | None = None
        self.period_s: float | None = None
        self.n = n_max

    def observe_period(self, interval_s: float) -> None:
        """One interval between consecutive frames of the track's camera (s), by their capture stamps. Intervals
        longer than twice the current estimate (a dropped frame, a pause) are not the camera's period."""
        if not (math.isfinite(interval_s) and interval_s > 0):
            return
        if self.period_s is None:
            self.period_s = interval_s
        elif interval_s <= 2.0 * self.period_s:
            self.period_s += SMOOTHING * (interval_s - self.period_s)

    def observe_reply(self, n_rois: int, roundtrip_s: float, worker_compute_s: float | None) -> None:
        """A tracking reply: its request's RoI count, round trip on the filter's clock (s) and the worker's own
        compute time for it (s; None when the worker did not report it: then all of the round trip is taken as
        scaling with n)."""
        if n_rois < 1 or not (math.isfinite(roundtrip_s) and roundtrip_s > 0):
            return
        compute = roundtrip_s if worker_compute_s is None or not math.isfinite(worker_compute_s) else worker_compute_s
        per = max(compute, 0.0) / n_rois
        fixed = max(roundtrip_s - per * n_rois, 0.0)
        if self.per_roi_s is None:
            self.per_roi_s, self.fixed_s = per, fixed
        else:
            self.per_roi_s += SMOOTHING * (per - self.per_roi_s)
            self.fixed_s += SMOOTHING * (fixed - self.fixed_s)

    def observe_late(self, n_rois: int, waited_s: float) -> None:
        """A tracking request of ``n_rois`` given up after ``waited_s`` without its reply: its round trip was at
        least that. When the model predicts less (or has no measurement yet), the wait is taken as a round trip
        scaling with n, so the next choice shrinks instead of repeating a count that cannot fit."""
        if n_rois < 1 or not (math.isfinite(waited_s) and waited_s > 0):
            return
        predicted = self.predicted_s(n_rois)
        if predicted is None or predicted < waited_s:
            self.observe_reply(n_rois, waited_s, None)

    def predicted_s(self, n: int) -> float | None:
        """The model's round trip for ``n`` RoIs (s), None before the first reply."""
        if self.per_roi_s is None:
            return None
        return self.fixed_s + self.per_roi_s * n

    def choose(self, reply_limit_s: float | None = None) -> BudgetChoice:
        """The particle count for the next frame (remembered: the next choice steps from it). ``reply_limit_s``:
        the round trip after which the caller gives a reply up; the target never exceeds ``fraction`` × it, so
        a slow camera (a long period) does not license round trips that will be given up as late."""
        if self.fraction is None or self.per_roi_s is None or self.period_s is None:
            return BudgetChoice(self.n)
        target = self.fraction * self.period_s
        if reply_limit_s is not None and math.isfinite(reply_limit_s) and reply_limit_s > 0:
            target = min(target, self.fraction * reply_limit_s)
        room = target - self.fixed_s
        fit = int(room / self.per_roi_s) if self.per_roi_s > 0 else self.n_max
        lo = max(self.n_min, int(math.floor(self.n * MAX_STEP_DOWN)))
        hi = min(self.n_max, max(int(math.ceil(self.n * MAX_STEP_UP)), self.n + 1))
        self.n = int(min(max(fit, lo), hi))
        return BudgetChoice(self.n, target * 1e3, self.predicted_s(self.n) * 1e3)
