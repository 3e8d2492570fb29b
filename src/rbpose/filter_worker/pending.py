"""Plans whose replies have not come, and pipelining: a second tracking plan in flight (docs/algorithm.md §11.7).

With one plan pending at a time a track's pose period is the scoring round trip; over a slow link that is
most of the period. A pipelined plan is made on top of the older plan's *unmeasured* prediction: resampled by
the weights known then (when the ESS is low) and moved, its particles' ancestors recorded. When the older
reply comes it corrects the state it was made for; the newer prediction is then made again from that
posterior (:func:`replayed_prediction`): each particle the copy of its ancestor, weighted by the likelihood the
older reply gave that ancestor (its weight before resampling is already in the draw), at the translation the
newer plan scored, its rotations diffused from the ancestor's posterior — and the newer reply corrects that.
The translation particles are a proper sequential Monte Carlo sample (the older likelihood arrives one
resampling late); the rotation posteriors lose only what the older reply added outside the newer plan's
support (its top-k entries).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rbpose.common.geometry import translation_to_uvz
from rbpose.filter_worker.motion import diffused_rotations
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.particles import TranslationParticles
from rbpose.filter_worker.rotation import RotationGraph, RotationPosterior

if TYPE_CHECKING:
    from rbpose.filter_worker.rbpf import ScoringPlan
    from rbpose.filter_worker.replies import Scores

__all__ = ["PendingPlan", "answered", "replayed_prediction", "scored_candidates"]


@dataclass
class PendingPlan:
    """A plan whose reply has not come. For a tracking plan made on top of an older one still pending
    (:meth:`RBPFTracker.plan` ``pipelined``): ``uvz`` its particles' predicted (u, v, z), ``dt`` its interval,
    ``prior`` its predicted rotations (on the plan's support), ``ancestors`` its resampling; ``base`` is set on
    the older plan: its predicted state (particles, rotations, seconds since the last velocity update) that its
    reply corrects; ``replay``: the older reply came (the older prior it corrected), the prediction is to be
    made again from that posterior (:func:`replayed_prediction`)."""

    plan: ScoringPlan
    uvz: np.ndarray | None = None  # candidates of an init / search plan; predicted (u, v, z) of a pipelined one
    jitter: np.ndarray | None = None  # (C, 3) half-widths to spread particles drawn from the candidates
    dt: float = 0.0
    prior: RotationPosterior | None = None
    base: tuple[TranslationParticles, RotationPosterior, float] | None = None
    ancestors: np.ndarray | None = None  # (N,) the older particle each particle was resampled from (None: itself)
    replay: TranslationParticles | None = None  # set when the older reply came: the prior that reply corrected


def scored_candidates(pending: PendingPlan, scores: Scores, K: np.ndarray, depth_spread_m: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The candidates (C, 3) (u px, v px, z m) an init / search reply scored and their half-widths (C, 3): the
    plan's, or — when the worker moved them onto the frame's observed surface (``scores.translations``,
    docs/algorithm.md §18.5) — where it scored them, ± ``depth_spread_m`` in depth (the surface fixes the depth
    to within the object's own depth behind it)."""
    if scores.translations is None:
        return pending.uvz, pending.jitter
    uvz = translation_to_uvz(scores.translations, K)
    jitter = pending.jitter.copy()
    jitter[:, 2] = depth_spread_m
    return uvz, jitter


def answered(pending: list[PendingPlan], frame_id: int | None, counters: dict[str, int]) -> int | None:
    """Index in ``pending`` (oldest first) of the plan a reply for ``frame_id`` answers (a reply without an id,
    or to a plan without one, answers the oldest); None, counted in ``counters`` as ``unexpected_replies``
    (nothing pending) or ``late_replies`` (for another frame), when none does."""
    if not pending:
        counters["unexpected_replies"] += 1
        return None
    for i, q in enumerate(pending):
        if frame_id is None or q.plan.frame_id is None or q.plan.frame_id == frame_id:
            return i
    counters["late_replies"] += 1
    return None


def replayed_prediction(
    graph: RotationGraph, particles: TranslationParticles, rotations: RotationPosterior, q: PendingPlan,
    p: FilterParams,
) -> tuple[TranslationParticles, RotationPosterior]:
    """The prediction of the pipelined plan ``q`` made again from the posterior (``particles``, ``rotations``)
    of the plan it was made on top of, whose prior was ``q.replay`` (module docstring): particle i the copy of
    ``q.ancestors[i]`` weighted by that ancestor's likelihood ratio posterior / prior (or particle i itself,
    posterior weight, when nothing was resampled), moved to the translation ``q`` scored, rotations diffused
    over ``q.dt`` and expressed on ``q``'s support — mass off it is dropped; a particle left with none keeps its
    unmeasured prediction (``q.prior``)."""
    idx = q.ancestors
    if idx is not None:
        rotations = rotations.resampled(idx)
        particles = particles.resampled(idx).reweighted(particles.log_w[idx] - q.replay.log_w[idx])
    diffused, _ = diffused_rotations(graph, rotations, particles.weights, q.dt, p)
    return particles.moved(q.uvz), diffused.on_support(q.plan.support, q.prior)
