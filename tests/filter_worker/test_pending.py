"""A second tracking plan in flight (docs/algorithm.md §11.7): the tracker alone, with the synthetic measurement."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.common.geometry import rotation_angle_deg
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.rbpf import RBPFTracker, measurement_update
from rbpose.filter_worker.replies import checked_scores
from rbpose.filter_worker.rotation import RotationPosterior
from rbpose.filter_worker.synthetic import SyntheticSimilarity
from tests.filter_worker.filter_fixtures import DT, K, MovingObject, grid_codebook, grid_graph, score


def _started(obj: MovingObject, seed: int = 1) -> RBPFTracker:
    tracker = RBPFTracker(grid_codebook(), K, FilterParams(), np.random.default_rng(seed), grid_graph())
    tracker.init_from_pose(obj.pose(0))
    return tracker


def _errors(est, T):
    return np.linalg.norm(est.translation - T[:3, 3]), rotation_angle_deg(est.T_cam_obj[:3, :3], T[:3, :3])


def test_pipelined_plans_track_as_well_as_one_at_a_time():
    """Every frame planned before the previous reply is in (two in flight throughout): the object is tracked
    as well as one plan at a time, each reply's estimate is of the frame it answers, nothing is missed."""
    obj, model = MovingObject(seed=3), SyntheticSimilarity(grid_codebook(), K)
    final = {}
    for pipelined in (False, True):
        rng = np.random.default_rng(0)
        tracker = _started(obj)
        errors = []
        waiting = None  # (frame, plan) sent and not answered yet
        for k in range(1, 42):
            plan = tracker.plan(DT, k, pipelined=pipelined)
            if pipelined:
                assert len(tracker._pending) == (1 if waiting is None else 2), (k, tracker.status)  # both out
                if waiting is not None:  # the older reply comes after the newer plan went out
                    j, older = waiting
                    assert tracker.update(score(model, older, obj.pose(j), rng), j)
                    errors.append(_errors(tracker.estimate(), obj.pose(j)))
                waiting = (k, plan)
            else:
                assert tracker.update(score(model, plan, obj.pose(k), rng), k)
                if k > 1:
                    errors.append(_errors(tracker.estimate(), obj.pose(k)))
        t = float(np.mean([e[0] for e in errors[-10:]]))
        r = float(np.median([e[1] for e in errors[-10:]]))
        final[pipelined] = (t, r, dict(tracker.counters))
    spacing = grid_codebook().spacing_deg
    for pipelined, (t, r, counters) in final.items():
        assert t < 0.01 and r < spacing, (pipelined, t, r)
        assert counters["missed_replies"] == 0 and counters["late_replies"] == 0
        assert counters["updates"] == 40 + (0 if pipelined else 1)
    assert final[True][2]["resamples"] > 0  # resampled by the weights known when planning


@pytest.mark.parametrize("ess_threshold", [0.0, 1.0])  # never / always resampled when planning
def test_the_older_reply_corrects_the_particles_the_newer_plan_moved(ess_threshold):
    """The older reply reweights the very particles a plain update would; the newer plan's state is then that
    posterior carried to the particles the newer plan scored: their translations, weighted by their ancestors'
    likelihood ratio (or the posterior itself when nothing was resampled), on the newer plan's support."""
    obj, model = MovingObject(seed=5), SyntheticSimilarity(grid_codebook(), K)
    rng = np.random.default_rng(2)
    tracker = RBPFTracker(grid_codebook(), K, FilterParams(ess_threshold=ess_threshold), np.random.default_rng(1),
                          grid_graph())
    tracker.init_from_pose(obj.pose(0))
    for k in range(1, 6):  # settle
        tracker.update(score(model, tracker.plan(DT, k), obj.pose(k), rng), k)
    older = tracker.plan(DT, 6)
    newer = tracker.plan(DT, 7, pipelined=True)  # on top of frame 6's uniform (just resampled or not) weights
    assert tracker.update(score(model, older, obj.pose(6), rng), 6)
    newest = tracker.plan(DT, 8, pipelined=True)  # on top of frame 7's prediction replayed from frame 6's reply
    prior, prior_rotations, _ = tracker._pending[0].base
    reply7 = score(model, newer, obj.pose(7), rng)
    expected, _, _ = measurement_update(prior, prior_rotations, checked_scores(reply7, newer, tracker.n_rotations),
                                        tracker.params, tracker.n_rotations)
    newest_uvz, idx = tracker.particles.uvz.copy(), tracker._pending[1].ancestors
    assert (idx is None) == (ess_threshold == 0.0)
    assert tracker.update(reply7, 7)
    assert np.allclose(tracker.particles.log_w, expected.log_w)  # frame 7's posterior, as a plain update
    assert np.allclose(tracker.particles.uvz, expected.uvz)
    tracker.plan(DT, 9, pipelined=True)  # on top of frame 8's prediction replayed from frame 7's reply
    base_particles, base_rotations, _ = tracker._pending[0].base
    assert np.allclose(base_particles.uvz, newest_uvz)
    if idx is None:
        assert np.allclose(base_particles.log_w, expected.log_w)
    else:
        ratio = np.exp(expected.log_w[idx] - prior.log_w[idx])
        assert np.allclose(base_particles.weights, ratio / ratio.sum())
    assert np.array_equal(base_rotations.support, newest.support)
    assert np.allclose(base_rotations.prob.sum(axis=0), 1.0)
    assert tracker.update(score(model, newest, obj.pose(8), rng), 8)
    assert tracker.counters["missed_replies"] == 0


def test_a_newer_reply_supersedes_an_older_one_that_never_comes():
    obj, model = MovingObject(seed=3), SyntheticSimilarity(grid_codebook(), K)
    rng = np.random.default_rng(0)
    tracker = _started(obj)
    tracker.update(score(model, tracker.plan(DT, 1), obj.pose(1), rng), 1)
    older = tracker.plan(DT, 2)
    newer = tracker.plan(DT, 3, pipelined=True)
    assert tracker.update(score(model, newer, obj.pose(3), rng), 3)
    assert tracker.counters["missed_replies"] == 1 and not tracker._pending
    assert not tracker.update(score(model, older, obj.pose(2), rng), 2)  # the older reply, late: ignored
    assert tracker.counters["unexpected_replies"] == 1
    t, _ = _errors(tracker.estimate(), obj.pose(3))
    assert t < 0.02


def test_an_older_reply_that_loses_the_track_drops_the_newer_plan():
    obj, model = MovingObject(seed=3), SyntheticSimilarity(grid_codebook(), K)
    rng = np.random.default_rng(0)
    tracker = _started(obj)
    tracker.update(score(model, tracker.plan(DT, 1), obj.pose(1), rng), 1)
    frame, older = 2, tracker.plan(DT, 2)
    while tracker.status != "lost":  # the object is gone: every reply is a bad frame
        newer = tracker.plan(DT, frame + 1, pipelined=True)
        assert len(tracker._pending) == 2
        tracker.update(score(model, older, None, rng), frame)
        frame, older = frame + 1, newer
        assert frame < 20
    assert not tracker._pending  # the newer plan was dropped with the loss, and counted
    assert tracker.counters["missed_replies"] == 1
    assert not tracker.update(score(model, older, None, rng), frame)  # its reply, when it comes: ignored
    assert tracker.plan(DT, frame + 1, pipelined=True) is None  # a lost track plans nothing


def test_rotations_expressed_on_another_support():
    post = RotationPosterior(np.array([3, 5, 9], dtype=np.int32), np.array([[0.5, 0.0], [0.5, 0.0], [0.0, 1.0]]))
    fallback = RotationPosterior(np.array([9, 3, 7], dtype=np.int32), np.full((3, 2), 1 / 3))
    out = post.on_support(np.array([9, 3, 7], dtype=np.int32), fallback)
    assert out.support.tolist() == [9, 3, 7]
    assert np.allclose(out.prob[:, 0], [0.0, 1.0, 0.0])  # rotation 5 was off the support: dropped, renormalised
    assert np.allclose(out.prob[:, 1], [1.0, 0.0, 0.0])
    gone = RotationPosterior(np.array([5], dtype=np.int32), np.ones((1, 2)))
    assert np.allclose(gone.on_support(fallback.support, fallback).prob, fallback.prob)  # nothing left: fallback
