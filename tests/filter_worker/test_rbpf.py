"""The tracker in closed loop with a synthetic measurement model, its lifecycle and its input checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rbpose.common.geometry import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    pose_matrix,
    project_points,
    quaternion_angle_deg,
    quaternion_multiply,
    rotation_angle_deg,
)
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.rbpf import RBPFTracker, ScoreError, ScoringPlan, TrackStateError
from rbpose.filter_worker.synthetic import (
    SimilarityScores,
    SyntheticSimilarity,
    scores_from_similarities,
    synthetic_codebook,
)
from tests.filter_worker.filter_fixtures import (
    DT,
    HEIGHT,
    WIDTH,
    K,
    MovingObject,
    box_around,
    grid_codebook,
    grid_graph,
    score,
    step,
)


def _tracker(params: FilterParams | None = None, seed: int = 1) -> RBPFTracker:
    """A tracker whose `ok` follows the absolute thresholds alone (``ok_margin`` None): the synthetic
    measurement's similarity level wanders 0.86-0.93 on a right track as the pose moves against the 15° grid,
    which the relative rule (the default) reports `stale`, as it should; that rule is tested in
    ``test_lifecycle.py`` and measured on the hard-scene benchmark (``rbpose bench confidence``)."""
    params = (params or FilterParams()).override(ok_margin=None)
    return RBPFTracker(grid_codebook(), K, params, np.random.default_rng(seed), grid_graph())


def _box_started(rng_seed: int = 0, obj_seed: int = 3, params: FilterParams | None = None):
    """The common opening: a measurement rng, a moving object, its synthetic measurement and a tracker started
    from an offset, mis-scaled box around the object's first pose. Returns (rng, obj, model, tracker)."""
    rng = np.random.default_rng(rng_seed)
    obj = MovingObject(seed=obj_seed)
    model = SyntheticSimilarity(grid_codebook(), K)
    tracker = _tracker(params)
    tracker.init_from_box(*box_around(obj.pose(0)))
    return rng, obj, model, tracker


@pytest.mark.parametrize("motion_model", ["random_walk", "constant_velocity"])
def test_closed_loop_tracking_converges(motion_model):
    """From an offset, mis-scaled 2D box the translation error converges and the rotation error ends well
    below twice the codebook spacing, for a moving, rotating object."""
    rng, obj, model, tracker = _box_started(params=FilterParams(motion_model=motion_model))
    first = tracker.estimate()
    assert first.status == "initialising"
    t_err, r_err = [np.linalg.norm(first.translation - obj.pose(0)[:3, 3])], []
    for k in range(40):
        T = obj.pose(k)
        est = step(tracker, model, T, rng, k)
        # "ok" exactly when this frame's measurement confirms the pose; converging from the box it is not yet
        assert est.status == ("ok" if est.confidence >= tracker.params.confidence_threshold else "stale")
        assert est.status == "ok" or k < 2
        t_err.append(np.linalg.norm(est.translation - T[:3, 3]))
        r_err.append(rotation_angle_deg(est.T_cam_obj[:3, :3], T[:3, :3]))
        cov = est.covariance
        assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > -1e-12
    spacing = grid_codebook().spacing_deg
    assert t_err[0] > 0.02  # the box put the track ~3 cm off
    assert np.mean(t_err[-10:]) < 0.01
    assert max(r_err[-10:]) < 2 * spacing and np.median(r_err[-10:]) < spacing
    assert est.ambiguity < tracker.params.ok_max_ambiguity  # one mode: nothing far from the estimate
    assert tracker.counters["updates"] == 40 and tracker.counters["rejected_replies"] == 0


def test_symmetric_object_keeps_several_rotation_modes():
    """Object symmetric under 180° about its z axis, codebook closed under that symmetry: every entry has a
    twin that is exactly as similar. The posterior keeps both modes (resampling never collapses them, as
    rotations are integrated per particle) and the estimate is one of them, not their average."""
    rng = np.random.default_rng(1)
    flip = np.array([0.0, 0.0, 0.0, 1.0])  # wxyz: 180° about the object's z axis
    grid = grid_codebook().quaternions.astype(np.float64)
    cb = synthetic_codebook(quaternions=np.concatenate([grid, quaternion_multiply(grid, flip)]))
    obj = MovingObject(seed=4)
    model = SyntheticSimilarity(cb, K, symmetries=np.array([[1.0, 0, 0, 0], flip]))
    tracker = RBPFTracker(cb, K, FilterParams(), np.random.default_rng(2))
    tracker.init_from_box(*box_around(obj.pose(0), offset_px=(0, 0), scale=1.0))
    for k in range(25):
        est = step(tracker, model, obj.pose(k), rng, k)
    assert est.status == "ok" and est.modes.shape[0] >= 2
    assert est.mode_masses[:2].min() > 0.2
    # the filter's own status stays `ok`; the twin is the ambiguity a publisher may refuse `ok` for (§10.2)
    assert 0.2 < est.ambiguity < 0.8
    T = obj.pose(24)
    q_true = matrix_to_quaternion(T[:3, :3])
    q_twin = matrix_to_quaternion(T[:3, :3] @ axis_angle_to_matrix(np.array([0.0, 0.0, np.pi])))
    spacing = cb.spacing_deg

    def error(q):
        return min(quaternion_angle_deg(q, q_true), quaternion_angle_deg(q, q_twin))

    assert error(est.modes[0]) < 2 * spacing and error(est.modes[1]) < 2 * spacing
    assert quaternion_angle_deg(est.modes[0], est.modes[1]) > 150
    assert error(est.quaternion) < spacing


def _snapshot(tracker: RBPFTracker):
    return (tracker.particles.uvz.copy(), tracker.particles.log_w.copy(), tracker.rotations.support.copy(),
            tracker.rotations.prob.copy(), tracker.status, tracker.confidence)


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
               for x, y in zip(a, b, strict=True))


def test_bad_scores_are_rejected_with_a_clear_error_and_the_track_survives():
    rng = np.random.default_rng(2)
    obj = MovingObject(seed=5)
    model = SyntheticSimilarity(grid_codebook(), K)
    tracker = _tracker()
    tracker.init_from_pose(obj.pose(0))
    for k in range(3):
        step(tracker, model, obj.pose(k), rng, k)
    plan = tracker.plan(DT, 3)
    good = score(model, plan, obj.pose(3), rng)
    before = _snapshot(tracker)
    n, s = good.support_sims.shape

    def variant(**changes) -> SimilarityScores:
        fields = dict(support_sims=good.support_sims.copy(), top_idx=good.top_idx.copy(),
                      top_sims=good.top_sims.copy(), best=good.best.copy())
        fields.update(changes)
        return SimilarityScores(**fields)

    nan_sims = good.support_sims.copy()
    nan_sims[n // 2, s // 2] = np.nan
    inf_best = good.best.copy()
    inf_best[0] = np.inf
    big = good.support_sims.copy()
    big[0, 0] = 3.0
    bad = [
        (variant(support_sims=nan_sims), "NaN"),
        (variant(support_sims=big), "outside"),
        (variant(best=inf_best), "best"),
        (variant(support_sims=good.support_sims[:, :-1]), "support_sims has shape"),
        (variant(support_sims=np.zeros((0, s), np.float16), best=np.zeros(0, np.float32)), "empty"),
        (variant(top_idx=good.top_idx + 10**6), "top_idx"),
        (variant(top_sims=good.top_sims[:, :2]), "top_sims"),
        (object(), "no 'support_sims'"),
    ]
    for result, message in bad:
        with pytest.raises(ScoreError, match=message):
            tracker.update(result, 3)
        assert _same(before, _snapshot(tracker)), message
    assert tracker.counters["rejected_replies"] == len(bad)
    assert tracker.update(good, 3) and tracker.status == "ok"  # the pending plan is still usable


def test_nan_in_a_full_codebook_init_reply_is_rejected():
    rng, obj, model, tracker = _box_started(rng_seed=3, obj_seed=6)
    plan = tracker.plan(DT, 0)
    assert plan.kind == "init" and plan.support is None and plan.translations.shape == (300, 3)
    good = score(model, plan, obj.pose(0), rng)
    sims = good.support_sims.copy()
    sims[200, 17] = np.inf
    with pytest.raises(ScoreError, match="NaN/inf"):
        tracker.update(SimilarityScores(sims, good.top_idx, good.top_sims, good.best), 0)
    assert tracker.status == "initialising" and tracker.rotations is None
    assert tracker.update(good, 0) and tracker.status in ("ok", "stale") and tracker.particles.n == 100


def test_loss_and_recovery_by_global_search_without_ground_truth():
    """The object disappears (every RoI looks like background), the track goes lost, keeps predicting and
    searches; when the object reappears elsewhere a global search finds it and tracking resumes. The
    tracker never sees the true pose: only the measurement model does."""
    rng = np.random.default_rng(4)
    # The synthetic similarity falls off fast with the crop-centre error, so the coarse search grid peaks
    # lower (~0.54) than a tracked crop (~0.9): the search threshold is set for this similarity scale.
    params = FilterParams(search_threshold=0.5, lost_after_frames=3, search_interval_frames=5)
    model = SyntheticSimilarity(grid_codebook(), K)
    first = MovingObject(seed=7)
    second = MovingObject(seed=7, t0=(-0.12, 0.06, 0.75))  # reappears ~130 px away
    tracker = _tracker(params)
    tracker.init_from_pose(first.pose(0))
    statuses, found_at = [], None
    for k in range(60):
        T = first.pose(k) if k < 15 else (None if k < 30 else second.pose(k))
        if tracker.global_search_due:
            tracker.predict_only(DT, k)
            plan = tracker.global_search_plan(WIDTH, HEIGHT, k)
            if tracker.accept_global_search(score(model, plan, T, rng), k) and found_at is None:
                found_at = k
            statuses.append(tracker.status)
            continue
        est = step(tracker, model, T, rng, k)
        statuses.append(est.status)
    assert all(s == "ok" for s in statuses[:15])
    # Gone from frame 15: the frames before the track is declared lost are measured but not confirmed, so
    # they are never "ok" (the silent failure: a robot acting on a pose the image no longer supports).
    assert all(s in ("stale", "lost") for s in statuses[15:30])
    assert "lost" in statuses[15:30] and statuses[29] == "lost"
    assert tracker.counters["losses"] == 1 and tracker.counters["search_misses"] >= 2
    assert found_at is not None and 30 <= found_at <= 36
    # On probation ("initialising") until it scores the track's old level, within confirm_frames frames.
    confirmed_at = next(i for i in range(found_at + 1, 60) if statuses[i] == "ok")
    assert confirmed_at <= found_at + 1 + params.confirm_frames and tracker.counters["confirmed_finds"] == 1
    assert all(s == "initialising" for s in statuses[found_at:confirmed_at])
    after = statuses[confirmed_at:]
    assert set(after) <= {"ok", "stale"} and after.count("ok") >= 0.9 * len(after)
    final = tracker.estimate()
    assert np.linalg.norm(final.translation - second.pose(59)[:3, 3]) < 0.01
    spacing = grid_codebook().spacing_deg
    assert rotation_angle_deg(final.T_cam_obj[:3, :3], second.pose(59)[:3, :3]) < 2 * spacing
    assert tracker.counters["recoveries"] >= 1


def test_a_search_find_that_never_looks_like_the_object_is_rejected_and_its_spot_hidden():
    """While the object is hidden, a global search finds a lookalike (a dimmer copy sitting still elsewhere:
    background that resembles the object). Tracked, it never reaches the track's old similarity, so after
    confirm_frames it is rejected, the track is lost again, and the next searches ignore that spot; the object,
    back elsewhere, is found and confirmed although the lookalike still scores higher on the search grid."""
    rng = np.random.default_rng(11)
    params = FilterParams(search_threshold=0.5, confidence_threshold=0.6, lost_after_frames=3,
                          search_interval_frames=5, confirm_frames=4)
    real = SyntheticSimilarity(grid_codebook(), K)
    dim = SyntheticSimilarity(grid_codebook(), K, peak=0.85)  # tracked at ~0.81 < old level ~0.88 - 0.03
    obj = MovingObject(seed=7)
    back = MovingObject(seed=7, t0=(-0.12, 0.06, 0.75), v=(0.0, 0.0, 0.0))  # where it reappears
    cells = _tracker(params).global_search_plan(WIDTH, HEIGHT, 0).translations
    cell = cells[np.argmin(10 * np.abs(cells[:, 2] - 0.75) + np.abs(cells[:, 0] + 0.15))]  # on the grid: 0.80
    ghost = MovingObject(seed=9, t0=tuple(cell), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0))

    def scene(plan, k):
        full = dim.similarities(plan.translations, ghost.pose(k), rng)
        if k < 15 or k >= 55:
            full = np.maximum(full, real.similarities(plan.translations, (obj if k < 15 else back).pose(k), rng))
        return scores_from_similarities(full, plan.support, plan.top_k)

    tracker = _tracker(params)
    tracker.init_from_pose(obj.pose(0))
    log = []  # (frame, "search" | "frame", found, status)
    for k in range(90):
        if tracker.global_search_due:
            tracker.predict_only(DT, k)
            plan = tracker.global_search_plan(WIDTH, HEIGHT, k)
            log.append((k, "search", tracker.accept_global_search(scene(plan, k), k), tracker.status))
            continue
        plan = tracker.plan(DT, k)
        if plan is not None:
            tracker.update(scene(plan, k), k)
        log.append((k, "frame", None, tracker.status))
    c = tracker.counters
    first_find = next(k for k, kind, found, _ in log if kind == "search" and found)
    assert first_find < 55, log  # the ghost, while the object is hidden
    rejected_at = next(k for k, _, _, st in log if k > first_find and st == "lost")
    assert rejected_at <= first_find + 2 + params.confirm_frames  # refine frame + confirm_frames tracked frames
    assert all(st == "initialising" for k, _, _, st in log if first_find <= k < rejected_at)
    hidden = [found for k, kind, found, _ in log if kind == "search" and rejected_at < k < 55]
    assert hidden and not any(hidden)  # the ghost's spot is hidden from the searches that follow
    assert c["rejected_finds"] >= 1 and c["confirmed_finds"] == 1 and tracker.status == "ok"
    final = tracker.estimate()
    assert np.linalg.norm(final.translation - back.pose(89)[:3, 3]) < 0.01


def test_a_lost_track_is_predicted_not_scored_so_a_lookalike_cannot_revive_it():
    """Between global searches a lost track's frames are predicted only (plan is None): however similar
    some crop near its drifting particles looks, only a global search re-initialises it."""
    rng = np.random.default_rng(6)
    model = SyntheticSimilarity(grid_codebook(), K)
    obj = MovingObject(seed=3)
    tracker = _tracker(FilterParams(lost_after_frames=3, search_interval_frames=5))
    tracker.init_from_pose(obj.pose(0))
    k = 0
    while tracker.status != "lost":
        k += 1
        assert k < 20, "the track never went lost without its object"
        step(tracker, model, None, rng, k)
    assert tracker.global_search_due  # at once on loss; the object is still away: a miss
    k += 1
    tracker.predict_only(DT, k)
    assert not tracker.accept_global_search(score(model, tracker.global_search_plan(WIDTH, HEIGHT, k), None, rng), k)
    before = dict(tracker.counters)
    for j in range(k + 1, k + 5):  # the object is back where the particles are, but nothing is scored
        assert not tracker.global_search_due
        assert tracker.plan(DT, j) is None
        assert tracker.status == "lost"
    assert tracker.counters["predictions"] == before["predictions"] + 4
    # A reply nobody asked for (e.g. a track plan of a frame before the loss) changes nothing.
    unasked = ScoringPlan(tracker.particles.translations(K), tracker.rotations.support.copy(), 8, "track", k + 4)
    assert not tracker.update(score(model, unasked, obj.pose(k + 4), rng), k + 4)
    assert tracker.status == "lost" and tracker.counters["updates"] == before["updates"]


def test_frames_without_measurements_keep_the_rotation_support_bounded():
    """Stale or lost frames dilate the rotation support; it is cut back to support_max_size before each
    diffusion step, so it never spreads over the whole codebook, and every distribution stays normalised."""
    params = FilterParams(support_max_size=200)
    tracker = _tracker(params)
    tracker.init_from_pose(MovingObject(seed=2).pose(0))
    degree = grid_graph().neighbours.shape[1]
    for k in range(1, 40):
        assert tracker.predict_only(0.15 if k % 3 else DT, k)  # long gaps: several diffusion steps
        assert tracker.rotations.size <= params.support_max_size * degree
        np.testing.assert_allclose(tracker.rotations.prob.sum(axis=0), 1.0, atol=1e-9)
    assert tracker.counters["support_cuts"] > 0
    assert tracker.rotations.size < grid_codebook().quaternions.shape[0] / 2


def test_detector_free_start_by_global_search():
    rng = np.random.default_rng(5)
    model = SyntheticSimilarity(grid_codebook(), K)
    obj = MovingObject(seed=8, t0=(0.0, 0.0, 0.75))
    tracker = _tracker(FilterParams(search_threshold=0.5))
    assert tracker.global_search_due and tracker.status == "initialising"
    with pytest.raises(TrackStateError, match="not initialised"):
        tracker.plan(DT, 0)
    lost_plan = tracker.global_search_plan(WIDTH, HEIGHT, 0)  # its reply never comes
    assert tracker.global_search_due  # so the caller can search again
    plan = tracker.global_search_plan(WIDTH, HEIGHT, 1)
    assert plan.kind == "search" and plan.support is None and plan.translations.shape[0] <= 2048
    assert not tracker.accept_global_search(score(model, lost_plan, obj.pose(0), rng), 0)  # late: ignored
    assert tracker.counters["missed_replies"] == 1 and tracker.counters["late_replies"] == 1
    assert tracker.accept_global_search(score(model, plan, obj.pose(0), rng), 1)
    assert not tracker.global_search_due
    for k in range(2, 16):
        est = step(tracker, model, obj.pose(k), rng, k)
    assert est.status == "ok" and np.linalg.norm(est.translation - obj.pose(15)[:3, 3]) < 0.01


def test_duplicate_older_and_late_frames_are_ignored_and_counted():
    rng = np.random.default_rng(6)
    obj = MovingObject(seed=9)
    model = SyntheticSimilarity(grid_codebook(), K)
    tracker = _tracker()
    tracker.init_from_pose(obj.pose(0))
    step(tracker, model, obj.pose(5), rng, 5)
    before = _snapshot(tracker)
    assert tracker.plan(DT, 5) is None and tracker.plan(DT, 3) is None and not tracker.predict_only(DT, 4)
    assert _same(before, _snapshot(tracker))
    plan = tracker.plan(DT, 6)
    reply = score(model, plan, obj.pose(6), rng)
    assert not tracker.update(reply, 5)  # a reply for another frame than the pending one
    assert tracker.update(reply, 6)
    assert not tracker.update(reply, 6)  # nothing pending any more
    c = tracker.counters
    counts = (c["duplicate_frames"], c["older_frames"], c["late_replies"], c["unexpected_replies"])
    assert counts == (1, 2, 1, 1)


def test_missing_reply_leaves_a_stale_prediction():
    rng = np.random.default_rng(7)
    obj = MovingObject(seed=10)
    model = SyntheticSimilarity(grid_codebook(), K)
    tracker = _tracker()
    tracker.init_from_pose(obj.pose(0))
    assert tracker.estimate().status == "initialising"
    step(tracker, model, obj.pose(0), rng, 0)
    assert tracker.status == "ok"
    tracker.plan(DT, 1)  # its reply never comes
    assert tracker.estimate().status == "stale"
    assert tracker.predict_only(2 * DT, 3) and tracker.status == "stale"
    assert tracker.counters["missed_replies"] == 1
    est = step(tracker, model, obj.pose(4), rng, 4)
    assert est.status == "ok" and np.linalg.norm(est.translation - obj.pose(4)[:3, 3]) < 0.02


def test_init_from_pose_and_box_geometry():
    obj = MovingObject(seed=11)
    T = obj.pose(0)
    tracker = _tracker()
    tracker.init_from_pose(T)
    est = tracker.estimate()
    np.testing.assert_allclose(est.translation, T[:3, 3], atol=1e-9)
    assert rotation_angle_deg(est.T_cam_obj[:3, :3], T[:3, :3]) < grid_codebook().spacing_deg
    # the largest box the object can have at depth z (its diameter seen from its near half) puts the far end
    # of the candidates at z: z0 · (1 + spread) = z (rbpose.common.roi.box_depth)
    cb, p = grid_codebook(), tracker.params
    side = cb.diameter_m * K[0, 0] / (T[2, 3] - cb.diameter_m / 2)
    u, v = project_points(T[:3, 3], K)
    tracker.init_from_box(u - side / 2, v - side / 2, side, side)
    z = tracker.particles.uvz[:, 2]
    assert tracker.particles.n == 300 and abs(z.max() - T[2, 3]) < 0.01 * T[2, 3]
    assert abs(np.median(z) - T[2, 3] / (1 + p.box_depth_spread)) < 0.05 * T[2, 3]
    # the old rule, box_to_crop_ratio set: a box exactly the crop size at depth z gives candidates around z
    legacy = _tracker(FilterParams(box_to_crop_ratio=1.0))
    legacy.init_from_box(*box_around(T, offset_px=(0, 0), scale=1.0))
    assert abs(np.median(legacy.particles.uvz[:, 2]) - T[2, 3]) < 0.05 * T[2, 3]
    with pytest.raises(ValueError, match="box"):
        tracker.init_from_box(10, 10, 0, 5)
    with pytest.raises(ValueError, match="rotation"):
        tracker.init_from_pose(pose_matrix(np.diag([1.0, 1.0, -1.0]), T[:3, 3]))


def test_a_region_rejected_again_is_hidden_twice_as_long():
    """A static lookalike is found and rejected again and again: each rejection of the same region (within a
    crop side, at about its depth) doubles how many searches skip it; another region starts at the base count, and
    the same place at another grid depth (a zoomed view of it, which may be the object) is never hidden."""
    from rbpose.filter_worker import lookalikes
    from rbpose.filter_worker.replies import Scores

    tracker = _tracker()
    spot = np.array([300.0, 200.0, 0.8])
    # near the spot (0.95 m: within DEPTH_BAND), far away, the spot's place at another grid depth
    cand = np.array([[310.0, 195.0, 0.95], [600.0, 50.0, 0.8], [300.0, 200.0, 1.6]])

    def hidden_searches() -> int:
        n = 0
        while True:
            scores = Scores(np.zeros((3, 0)), np.zeros((3, 1), np.int64), np.full((3, 1), 0.9, np.float16),
                            np.full(3, 0.9, np.float32), 0.9)
            out = tracker.lookalikes.suppressed(cand, scores)
            if out.best[0] > 0:
                return n
            assert out.best[1] > 0 and out.best[2] > 0  # far away or another depth: never hidden
            n += 1

    tracker.lookalikes.reject(spot)
    assert hidden_searches() == lookalikes.HIDE_SEARCHES
    tracker.lookalikes.reject(spot + [20.0, -10.0, 0.15])  # the same patch again
    assert hidden_searches() == 2 * lookalikes.HIDE_SEARCHES
    tracker.lookalikes.reject(np.array([600.0, 50.0, 0.8]))  # a new region: the base count
    assert tracker.lookalikes.regions[-1].searches_left == lookalikes.HIDE_SEARCHES


def test_hiding_a_lookalike_keeps_the_replys_depth_scores_and_scored_translations():
    """The suppressed scores of a search are the reply's but for the hidden candidates' similarities: the depth
    scores and where the worker scored the candidates come through (lost before session 11, so a search after a
    rejected find went without its depth term and its depth check)."""
    from rbpose.filter_worker.replies import Scores

    tracker = _tracker()
    cand = np.array([[310.0, 195.0, 0.9], [600.0, 50.0, 0.8]])
    tracker.lookalikes.reject(np.array([300.0, 200.0, 0.8]))
    depth, moved = np.array([0.7, 0.3]), np.array([[0.0, 0.0, 1.0], [0.2, 0.1, 0.9]])
    scores = Scores(np.zeros((2, 0)), np.zeros((2, 1), np.int64), np.full((2, 1), 0.9, np.float16),
                    np.full(2, 0.9, np.float32), 0.9, depth, moved)
    out = tracker.lookalikes.suppressed(cand, scores)
    assert out.best[0] < 0 and out.best[1] > 0
    assert out.depth is depth and out.translations is moved


def test_a_plan_for_fewer_or_more_particles_resamples_to_that_count_and_keeps_tracking():
    """The compute budget's choice (docs/algorithm.md §16): the particles are resampled to the count asked for,
    weights uniform, the rotation posterior carried with them; tracking goes on at any count."""
    rng = np.random.default_rng(4)
    obj = MovingObject(seed=5)
    model = SyntheticSimilarity(grid_codebook(), K)
    tracker = _tracker()
    tracker.init_from_pose(obj.pose(0))
    counts = [100] * 5 + [40] * 10 + [25] * 10 + [80] * 10
    for k, n in enumerate(counts, start=1):
        T = obj.pose(k)
        plan = tracker.plan(DT, k, n_particles=n)
        assert plan.translations.shape == (n, 3)
        assert tracker.particles.n == n and tracker.rotations.prob.shape[1] == n
        tracker.update(score(model, plan, T, rng), k)
        est = tracker.estimate()
        assert np.isclose(tracker.particles.weights.sum(), 1.0)
    assert tracker.counters["resizes"] == 3  # 100 → 40 → 25 → 80, the first five at the configured count
    assert np.linalg.norm(est.translation - T[:3, 3]) < 0.02 and est.status == "ok"


def _with_depth(result: SimilarityScores, depth: np.ndarray | None, translations: np.ndarray | None = None):
    """The synthetic reply as a decoded ScoreReply carries it: with a ``depth_scores`` attribute (and the
    ``translations`` scored, when the scorer moved them onto the surface)."""
    import dataclasses

    @dataclasses.dataclass
    class WithDepth(SimilarityScores):
        depth_scores: np.ndarray | None = None
        translations: np.ndarray | None = None

    return WithDepth(result.support_sims, result.top_idx, result.top_sims, result.best, depth_scores=depth,
                     translations=translations)


def _onto_surface(plan, T: np.ndarray) -> np.ndarray:
    """What the worker does for an ``on_surface`` plan, for the synthetic object (no other surface in its world):
    each translation moved along its ray to the object's depth ``T[2, 3]``; (N, 3) float32."""
    return (plan.translations * (T[2, 3] / plan.translations[:, 2])[:, None]).astype(np.float32)


def _run_with_depth(params: FilterParams, depth_of, frames: int = 30, seed: int = 4,
                    scale_sigma: float = 0.1) -> list[np.ndarray]:
    """Estimated translations of a tracker over ``frames`` frames whose replies carry ``depth_of(plan, T)``
    (``scale_sigma``: how sharply the synthetic colour similarity tells depth, in log-depth)."""
    rng = np.random.default_rng(seed)
    obj = MovingObject(seed=3)
    model = SyntheticSimilarity(grid_codebook(), K, scale_sigma=scale_sigma)
    tracker = _tracker(params, seed=seed)
    tracker.init_from_pose(obj.pose(0))
    out = []
    for k in range(1, frames):
        T = obj.pose(k)
        plan = tracker.plan(DT, k)
        tracker.update(_with_depth(score(model, plan, T, rng), depth_of(plan, T)), k)
        out.append(tracker.estimate().translation.copy())
    return out


def test_replies_without_depth_give_bit_identical_poses():
    """A frame without depth (no ``depth_scores``), or depth with the depth term off, leaves the RGB path bit for
    bit as it was (docs/algorithm.md §18)."""
    def z_depth(plan, T):
        return np.clip(1 - np.abs(plan.translations[:, 2] - T[2, 3]) / 0.02, 0, 1)

    plain = _run_with_depth(FilterParams(), lambda plan, T: None)
    off = _run_with_depth(FilterParams(depth_sigma=None), z_depth)
    on = _run_with_depth(FilterParams(), z_depth)
    assert all(np.array_equal(a, b) for a, b in zip(plain, off, strict=True))
    assert not all(np.array_equal(a, b) for a, b in zip(plain, on, strict=True))


def test_depth_scores_pull_the_particles_to_the_right_depth():
    """With a colour similarity nearly blind to depth (scale σ 1 in log-depth), depth scores that say where the
    surface is (here: 1 − |Δz| / 2 cm of the particle's reference point) tighten the depth estimate; a particle
    without a reading (-1) is left alone."""
    obj = MovingObject(seed=3)

    def z_depth(plan, T):
        # the synthetic object's reference point is its origin (grid codebook centre 0)
        d = np.clip(1 - np.abs(plan.translations[:, 2] - T[2, 3]) / 0.02, 0, 1)
        d[::7] = -1.0
        return d

    def z_err(run):
        return np.mean([abs(t[2] - obj.pose(k + 1)[2, 3]) for k, t in enumerate(run)][5:])

    rgb = _run_with_depth(FilterParams(), lambda plan, T: None, scale_sigma=1.0)
    rgbd = _run_with_depth(FilterParams(), z_depth, scale_sigma=1.0)
    assert z_err(rgbd) < 0.6 * z_err(rgb), (z_err(rgbd), z_err(rgb))


def test_bad_depth_scores_are_refused():
    rng = np.random.default_rng(0)
    obj = MovingObject(seed=3)
    model = SyntheticSimilarity(grid_codebook(), K)
    tracker = _tracker()
    tracker.init_from_pose(obj.pose(0))
    plan = tracker.plan(DT, 1)
    res = score(model, plan, obj.pose(1), rng)
    n = plan.translations.shape[0]
    for bad, what in ((np.full(n - 1, 0.5), "shape"), (np.full(n, 1.5), r"\[0, 1\]"), (np.full(n, np.nan), r"\[0, 1\]"),
                      (np.full(n, -0.5), r"\[0, 1\]")):
        with pytest.raises(ScoreError, match=what):
            tracker.update(_with_depth(res, bad), 1)
    assert tracker.update(_with_depth(res, np.full(n, 0.5)), 1)


def test_a_search_find_whose_depth_disagrees_is_no_find():
    """A global search whose colour finds the object where the frame's depth says no such surface is (every
    candidate's depth agreement 0.3 < find_depth_min) is a miss: nothing starts; the same find with agreeing depth
    starts the track, its first frame measured with that depth (docs/algorithm.md §18.2)."""
    rng = np.random.default_rng(5)
    model = SyntheticSimilarity(grid_codebook(), K)
    obj = MovingObject(seed=8, t0=(0.0, 0.0, 0.75))
    tracker = _tracker(FilterParams(search_threshold=0.5, search_refine_frac=0.0))  # particles from the find
    plan = tracker.global_search_plan(WIDTH, HEIGHT, 0)
    n = plan.translations.shape[0]
    res = score(model, plan, obj.pose(0), rng)
    assert not tracker.accept_global_search(_with_depth(res, np.full(n, 0.3)), 0)
    assert tracker.counters["depth_refused_finds"] == 1 and tracker.counters["search_misses"] == 1
    assert tracker.global_search_due and tracker.status == "initialising"
    assert not plan.on_surface  # before any reply said the frames have depth
    plan = tracker.global_search_plan(WIDTH, HEIGHT, 1)
    assert plan.on_surface and np.unique(plan.translations[:, 2]).size == 1  # one layer, moved by the scorer
    T = obj.pose(1)
    moved = _onto_surface(plan, T)
    res = score(model, dataclasses.replace(plan, translations=moved), T, rng)
    assert tracker.accept_global_search(_with_depth(res, np.full(moved.shape[0], 0.9), moved), 1)
    assert tracker.life.depth_agreement == pytest.approx(0.9)
    # the particles start where the scorer scored the candidates: at the object's depth ± surface_depth_spread_m
    z = tracker.particles.uvz[:, 2]
    assert np.abs(z - T[2, 3]).max() <= tracker.params.surface_depth_spread_m + 1e-9


def test_a_box_start_takes_its_depth_from_the_surface_the_scorer_found():
    """A box start's candidates span ± box_depth_spread in depth; the scorer moves them onto the observed surface
    (docs/algorithm.md §18.5) and says where: the particles start there, ± surface_depth_spread_m, not over the
    box's depth range."""
    rng, obj, model, tracker = _box_started()
    plan = tracker.plan(DT, 1)
    assert plan.kind == "init" and plan.on_surface
    T = obj.pose(1)
    moved = _onto_surface(plan, T)
    res = score(model, dataclasses.replace(plan, translations=moved), T, rng)
    assert tracker.update(_with_depth(res, np.full(moved.shape[0], 0.9), moved), 1)
    z = tracker.particles.uvz[:, 2]
    assert np.abs(z - T[2, 3]).max() <= tracker.params.surface_depth_spread_m + 1e-9
    assert abs(tracker.estimate().translation[2] - T[2, 3]) < 0.01


def test_bad_scored_translations_are_refused():
    """A reply's scored translations (the worker moved the candidates onto the surface) of the wrong shape, not
    finite or not in front of the camera are refused before anything changes."""
    rng, obj, model, tracker = _box_started()
    plan = tracker.plan(DT, 1)
    res = score(model, plan, obj.pose(1), rng)
    n = plan.translations.shape[0]
    good = _onto_surface(plan, obj.pose(1))
    for bad, what in ((good[:-1], "shape"), (np.full_like(good, np.nan), "finite"), (good * [1, 1, -1], "z > 0")):
        with pytest.raises(ScoreError, match=what):
            tracker.update(_with_depth(res, np.full(n, 0.9), bad), 1)
    assert tracker.counters["rejected_replies"] == 3
    assert tracker.update(_with_depth(res, np.full(n, 0.9), good), 1)


def test_the_estimate_is_computed_once_per_state_and_anew_for_every_step():
    """The scheduler asks for the estimate of one state up to three times (the refinement's start, its fusion,
    the pose); it is computed once per state, and every step (plan, update, a re-centring by the refinement)
    gives a fresh one equal to computing it from scratch."""
    from rbpose.filter_worker.rbpf import estimate_pose

    rng, obj, model, tracker = _box_started()
    for k in range(3):
        step(tracker, model, obj.pose(k), rng, k)
    first = tracker.estimate()
    assert tracker.estimate() is first
    plan = tracker.plan(DT, 3)
    predicted = tracker.estimate()
    assert predicted is not first and tracker.estimate() is predicted
    tracker.update(score(model, plan, obj.pose(3), rng), 3)
    updated = tracker.estimate()
    assert updated is not predicted
    fresh = estimate_pose(tracker.particles, tracker.rotations, tracker.graph, tracker.K, tracker._center,
                          tracker.params, tracker._spacing_rad, tracker.life.confidence, tracker.status, 3,
                          tracker.codebook)
    assert np.array_equal(updated.T_cam_obj, fresh.T_cam_obj) and np.array_equal(updated.covariance, fresh.covariance)
    tracker.particles = tracker.particles.moved(tracker.particles.uvz + 1.0)  # replaced from outside
    assert tracker.estimate() is not updated
    tracker.life.predicted()  # the status changes (measured -> predicted): a new estimate, same particles
    assert tracker.estimate().status == "stale"


@pytest.mark.parametrize("cells", [1, 8])
def test_a_find_is_refined_around_the_best_distinct_cells_so_an_object_between_them_beats_a_lookalike(cells):
    """The encoder's similarity falls off within a tenth of a crop side, so an object between grid cells scores
    below a lookalike sitting on one (docs/algorithm.md §11.3). Refined around the find alone (1), the track starts
    on the lookalike; refined on a pattern around the 8 best distinct cells (the default), on the object."""
    rng = np.random.default_rng(0)
    tracker = _tracker(FilterParams(search_refine_cells=cells))
    real = SyntheticSimilarity(grid_codebook(), K, centre_sigma=0.12, scale_sigma=0.12)
    dim = SyntheticSimilarity(grid_codebook(), K, peak=0.85, centre_sigma=0.12, scale_sigma=0.12)
    plan = tracker.global_search_plan(WIDTH, HEIGHT, 0)
    grid = plan.translations.astype(np.float64)
    ghost = pose_matrix(np.eye(3), grid[np.argmin(10 * np.abs(grid[:, 2] - 0.75) + np.abs(grid[:, 0] + 0.15))])
    home = grid[np.argmin(10 * np.abs(grid[:, 2] - 0.75) + np.abs(grid[:, 0] - 0.1) + np.abs(grid[:, 1] - 0.05))]
    uv = project_points(home[None], K)[0] + 0.12 * 1.2 * grid_codebook().diameter_m * K[0, 0] / home[2]
    z = home[2] * 1.12  # 0.12 of a crop side off a cell in u and v, 12 % in scale
    obj = pose_matrix(np.eye(3), np.array([(uv[0] - K[0, 2]) * z / K[0, 0], (uv[1] - K[1, 2]) * z / K[1, 1], z]))

    def scene(p):
        full = np.maximum(dim.similarities(p.translations, ghost, rng), real.similarities(p.translations, obj, rng))
        return scores_from_similarities(full, p.support, p.top_k)

    reply = scene(plan)
    near = np.argsort(np.linalg.norm(grid - obj[:3, 3], axis=1))[:8]
    assert reply.best[near].max() < 0.5 < 0.75 < reply.best.max()  # the grid's find is the lookalike
    assert tracker.accept_global_search(reply, 0)
    for k in range(1, 6):
        tracker.update(scene(tracker.plan(DT, k)), k)
    t = tracker.estimate().translation
    if cells == 1:
        assert np.linalg.norm(t - ghost[:3, 3]) < 0.01
    else:
        assert np.linalg.norm(t - obj[:3, 3]) < 0.01 and tracker.status == "ok"
