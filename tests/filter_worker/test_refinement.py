"""Fusing the refined pose with the filter: the gates, the chain, the symmetric angle, the re-centring."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix
from rbpose.filter_worker.params import FilterParams, ParamsError
from rbpose.filter_worker.particles import TranslationParticles
from rbpose.filter_worker.refinement import (
    RefinedChain,
    published_refined,
    recentred,
    refined_covariance,
    too_uncertain,
)

P = FilterParams(refine_gate_d=0.1, refine_gate_deg=20.0, refine_min_contour=0.5)
D = 0.2  # object diameter (m): the translation gate is 2 cm
CENTER = np.array([0.0, 0.0, 0.05])


def _estimate(T):
    return SimpleNamespace(T_cam_obj=T, translation=T[:3, 3])


def _pose(rotvec_deg=(0, 0, 0), t=(0.0, 0.0, 0.8)):
    return pose_matrix(axis_angle_to_matrix(np.radians(rotvec_deg)), np.asarray(t, float))


def test_an_agreeing_refined_pose_is_accepted_and_starts_the_next_request():
    chain = RefinedChain()
    est = _pose()
    refined = _pose((5, 0, 0), (0.01, 0.0, 0.8))
    asked = []

    def estimate_T():
        asked.append(1)
        return est

    assert np.array_equal(chain.start_pose(estimate_T), est) and asked == [1]  # no chain yet: the filter's estimate
    assert chain.fuse(refined, 0.9, 7, _estimate(est), P, D, None, CENTER)
    assert np.array_equal(chain.pose_for(7), refined) and chain.pose_for(8) is None
    assert np.array_equal(chain.start_pose(estimate_T), refined) and asked == [1]  # the estimate not even asked
    assert chain.counts == {"agreed": 1, "disagreed": 0, "held": 0, "unrefined": 0}


@pytest.mark.parametrize("refined, contour, why", [
    (_pose((0, 0, 0), (0.03, 0.0, 0.8)), 0.9, "3 cm off: beyond 0.1 diameters"),
    (_pose((0, 25, 0)), 0.9, "25 degrees off"),
    (_pose((0, 180, 0)), 0.9, "the flip of a near-symmetric view"),
    (_pose(), 0.3, "contour found on too few lines"),
])
def test_a_disagreeing_refined_pose_breaks_the_chain(refined, contour, why):
    chain = RefinedChain()
    est = _pose()
    assert chain.fuse(_pose((2, 0, 0)), 0.9, 1, _estimate(est), P, D, None, CENTER)
    assert not chain.fuse(refined, contour, 2, _estimate(est), P, D, None, CENTER), why
    assert chain.pose is None and chain.pose_for(2) is None and chain.counts["disagreed"] == 1
    assert np.array_equal(chain.start_pose(lambda: est), est)
    assert chain.contradicts(2) and not chain.contradicts(1)


def test_an_agreed_pose_whose_contour_is_weak_is_kept_but_not_ok():
    chain = RefinedChain()
    est = _pose()
    refined = _pose((2, 0, 0))
    assert P.refine_ok_contour == 0.8  # the shipped default
    assert chain.fuse(refined, 0.79, 1, _estimate(est), P, D, None, CENTER)  # agreed: published, chain goes on
    assert np.array_equal(chain.pose_for(1), refined) and chain.agreed_on(1) and chain.contradicts(1)
    assert chain.fuse(refined, 0.8, 2, _estimate(est), P, D, None, CENTER) and not chain.contradicts(2)
    off = FilterParams(refine_gate_d=0.1, refine_gate_deg=20.0, refine_min_contour=0.5, refine_ok_contour=None)
    assert chain.fuse(refined, 0.55, 3, _estimate(est), off, D, None, CENTER) and not chain.contradicts(3)
    with pytest.raises(ParamsError, match="refine_ok_contour"):
        FilterParams(refine_ok_contour=1.5)


def test_no_refined_pose_is_counted_and_resets():
    chain = RefinedChain()
    assert chain.fuse(_pose(), 0.9, 1, _estimate(_pose()), P, D, None, CENTER)
    assert not chain.fuse(None, 0.0, 2, _estimate(_pose()), P, D, None, CENTER)
    assert chain.pose is None and chain.counts["unrefined"] == 1 and chain.contradicts(2)  # did not converge
    assert not chain.fuse(None, 0.0, 3, _estimate(_pose()), P, D, None, CENTER, available=False)
    assert not chain.contradicts(3)  # the worker could not refine: no contradiction


def test_after_a_search_find_no_frame_is_ok_until_a_refined_pose_of_it_is_agreed():
    # A find (a lookalike can score above the object itself): the frames before the filter first agrees with a
    # refined pose are not `ok` — the init frame that has no refinement, a rejected one — then they may be.
    chain = RefinedChain()
    est = _pose()
    assert chain.fuse(_pose((2, 0, 0)), 0.9, 1, _estimate(est), P, D, None, CENTER) and not chain.contradicts(1)
    chain.await_agreement()
    assert chain.pose is None and chain.contradicts(2)  # the find's own frame: scored, never refined
    assert not chain.fuse(_pose((0, 0, 0), (0.05, 0.0, 0.8)), 0.9, 3, _estimate(est), P, D, None, CENTER)
    assert chain.contradicts(3) and chain.contradicts(4)  # rejected, and still nothing agreed
    assert chain.fuse(_pose((2, 0, 0)), 0.9, 5, _estimate(est), P, D, None, CENTER)
    assert not chain.contradicts(5) and not chain.contradicts(6)
    # a worker that cannot refine the object gives no second opinion to wait for
    chain.await_agreement()
    assert not chain.fuse(None, 0.0, 7, _estimate(est), P, D, None, CENTER, available=False)
    assert not chain.contradicts(7)


def test_translations_are_compared_at_the_reference_point():
    # same centre, rotations 10 degrees apart: the mesh origins differ by R c, the centres do not
    est = _pose((0, 0, 0), (0.0, 0.0, 0.8))
    R = axis_angle_to_matrix(np.radians([10, 0, 0]))
    c = est[:3, :3] @ CENTER + est[:3, 3]
    refined = pose_matrix(R, c - R @ CENTER)
    assert RefinedChain().fuse(refined, 0.9, 1, _estimate(est), P, 0.05, None, CENTER)


def test_a_discrete_symmetry_turn_of_the_refined_pose_is_agreed_with():
    """An egg box turned by its 180° symmetry is the same pose: the rotation gate measures modulo it."""
    est = pose_matrix(np.eye(3), np.array([0.0, 0.0, 0.5]))
    R = est[:3, :3] @ axis_angle_to_matrix(np.radians([0, 0, 180]))
    c = est[:3, :3] @ CENTER + est[:3, 3]
    refined = pose_matrix(R, c - R @ CENTER)
    sym = {"type": "discrete", "rotations": [axis_angle_to_matrix(np.radians([0, 0, 180])).reshape(-1).tolist()]}
    assert not RefinedChain().fuse(refined, 0.9, 1, _estimate(est), P, 0.05, None, CENTER)
    assert RefinedChain().fuse(refined, 0.9, 1, _estimate(est), P, 0.05, sym, CENTER)


def test_recentring_moves_the_lowest_weights_to_the_refined_translation():
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    rng = np.random.default_rng(0)
    uvz = np.c_[rng.uniform(300, 340, 10), rng.uniform(220, 260, 10), rng.uniform(0.7, 0.9, 10)]
    log_w = np.log(np.arange(1, 11) / 55.0)
    p = TranslationParticles(uvz, log_w)
    out = recentred(p, np.array([0.0, 0.0, 0.8]), K, 0.3, rng)
    moved = np.argsort(log_w)[:3]
    assert np.allclose(out.uvz[moved, :2], [320, 240], atol=5) and np.allclose(out.uvz[moved, 2], 0.8, rtol=0.02)
    assert np.array_equal(out.uvz[3:], uvz[3:]) and np.isclose(out.weights.sum(), 1.0)
    assert recentred(p, np.zeros(3), K, 0.0, rng) is p


def test_the_parameters_are_checked():
    assert FilterParams().refine_gate_d == 0.25  # on by default (RESULTS.md, session 7)
    assert FilterParams(refine_gate_d=None).refine_gate_d is None  # off
    with pytest.raises(ParamsError, match="refine_gate_d"):
        FilterParams(refine_gate_d=-1.0)
    with pytest.raises(ParamsError, match="refine_min_contour"):
        FilterParams(refine_min_contour=2.0)


def test_a_chain_the_filter_agreed_with_is_held_for_a_few_frames_when_the_filter_moves_away():
    hold = FilterParams(refine_gate_d=0.1, refine_gate_deg=20.0, refine_min_contour=0.5, refine_hold_frames=2)
    chain = RefinedChain()
    est = _pose()
    assert chain.fuse(_pose(), 0.9, 1, _estimate(est), hold, D, None, CENTER) and chain.agreed_on(1)
    away = _estimate(_pose((0, 0, 0), (0.2, 0.0, 0.8)))  # the filter jumped 20 cm
    for fid in (2, 3):
        refined = _pose((1, 0, 0), (0.001 * fid, 0.0, 0.8))
        assert not chain.fuse(refined, 0.9, fid, away, hold, D, None, CENTER)
        assert np.array_equal(chain.pose_for(fid), refined) and chain.contradicts(fid) and not chain.agreed_on(fid)
        assert np.array_equal(chain.start_pose(lambda: away.T_cam_obj), refined)
    assert not chain.fuse(_pose(), 0.9, 4, away, hold, D, None, CENTER)  # held long enough: back to the filter
    assert chain.pose is None and chain.pose_for(4) is None and chain.counts["held"] == 2
    # a chain whose contour is lost is not held
    assert chain.fuse(_pose(), 0.9, 5, _estimate(est), hold, D, None, CENTER)
    assert not chain.fuse(_pose(), 0.2, 6, away, hold, D, None, CENTER) and chain.pose is None


def test_with_depth_the_refined_pose_keeps_its_direction_and_rotation_and_takes_the_filters_range():
    """docs/algorithm.md §18.5: a refined pose 1.5 cm too deep along its ray, on a frame the filter weighed with
    depth, is published at the filter's range (its reference point's distance) with the refiner's rotation and
    line of sight; without depth, or with refine_range_from_depth off, exactly as refined. The gates judge the pose
    as refined."""
    est = _pose((0, 0, 0), (0.05, -0.02, 0.8))
    c_est = est[:3, :3] @ CENTER + est[:3, 3]
    R = axis_angle_to_matrix(np.radians([4.0, 0, 0]))
    c_ref = c_est * (1.0 + 0.015 / np.linalg.norm(c_est))  # 1.5 cm deeper along the same ray
    c_ref = c_ref + np.array([0.001, 0.0, 0.0])  # and 1 mm across it
    refined = pose_matrix(R, c_ref - R @ CENTER)
    chain = RefinedChain()
    assert chain.fuse(refined, 0.9, 1, _estimate(est), P, D, None, CENTER, measured_depth=True)
    out = chain.pose_for(1)
    c_out = out[:3, :3] @ CENTER + out[:3, 3]
    assert np.allclose(out[:3, :3], R)
    assert np.linalg.norm(c_out) == pytest.approx(np.linalg.norm(c_est))
    assert np.allclose(c_out / np.linalg.norm(c_out), c_ref / np.linalg.norm(c_ref))
    for params, depth in ((P, False), (P.override(refine_range_from_depth=False), True)):
        plain = RefinedChain()
        assert plain.fuse(refined, 0.9, 1, _estimate(est), params, D, None, CENTER, measured_depth=depth)
        assert np.array_equal(plain.pose_for(1), refined)
    # gated as refined: a refiner 5 cm off in range (the gate here is 2 cm) contradicts the filter, depth or not
    far = pose_matrix(R, c_est * (1.0 + 0.05 / np.linalg.norm(c_est)) - R @ CENTER)
    assert not RefinedChain().fuse(far, 0.9, 1, _estimate(est), P, D, None, CENTER, measured_depth=True)
    with pytest.raises(ParamsError, match="refine_range_from_depth"):
        FilterParams(refine_range_from_depth="yes")


def test_a_refined_pose_is_published_with_the_contours_covariance():
    """Across the ray refined_lateral_px at the range, along it refined_scale_px of the projected radius: at 1 m
    with f = 600 px a 0.2 m object spans r = 60 px, so 0.7 px → 1.17 mm across and 0.9 px → 1.5 % = 15 mm along;
    the rotation refined_rotation_px / r about each axis, the cross terms go."""
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    c = np.array([0.6, 0.0, 0.8])  # 1 m away, off the optical axis
    filt = np.full((6, 6), 1e-3) + np.eye(6)
    p = FilterParams(refined_lateral_px=0.7, refined_scale_px=0.9)
    codebook = SimpleNamespace(center_m=CENTER, diameter_m=0.2)
    T = pose_matrix(axis_angle_to_matrix(np.radians([20.0, 0.0, 0.0])), np.zeros(3))
    T[:3, 3] = c - T[:3, :3] @ CENTER  # the mesh origin of a pose whose reference point is at c
    cov = refined_covariance(filt, T, K, codebook, p)
    ray = c / np.linalg.norm(c)
    assert np.isclose(ray @ cov[:3, :3] @ ray, 0.015 ** 2)
    across = np.cross(ray, [0.0, 1.0, 0.0])
    across /= np.linalg.norm(across)
    assert np.isclose(across @ cov[:3, :3] @ across, (0.7 / 600) ** 2)
    assert np.isclose(np.array([0.0, 1.0, 0.0]) @ cov[:3, :3] @ np.array([0.0, 1.0, 0.0]), (0.7 / 600) ** 2)
    assert np.allclose(cov[3:, 3:], np.eye(3) * (1.16 / 60) ** 2)  # refined_rotation_px over the radius, rad
    assert not cov[:3, 3:].any() and not cov[3:, :3].any()
    # a continuous symmetry: the rotation about its axis is not measured, the filter's block stays
    turning = SimpleNamespace(center_m=CENTER, diameter_m=0.2, symmetry={"type": "continuous", "axis": [0, 0, 1]})
    assert np.array_equal(refined_covariance(filt, T, K, turning, p)[3:, 3:], filt[3:, 3:])
    # twice as far: the lateral σ doubles, the scale σ quadruples (the object half as big, at twice the range)
    T[:3, 3] = 2 * c - T[:3, :3] @ CENTER
    far = refined_covariance(filt, T, K, codebook, p)
    assert np.isclose(ray @ far[:3, :3] @ ray, 16 * 0.015 ** 2)
    assert refined_covariance(filt, T, K, codebook, FilterParams(refined_scale_px=None)) is filt
    with pytest.raises(ParamsError, match="refined_lateral_px"):
        FilterParams(refined_lateral_px=0.0)


def test_with_depth_the_range_variance_is_the_filters_and_a_vague_range_is_not_ok():
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    codebook = SimpleNamespace(center_m=np.zeros(3), diameter_m=0.2)
    T = pose_matrix(np.eye(3), np.array([0.0, 0.0, 1.0]))
    filt = np.diag([1e-4, 1e-4, 4e-6, 1e-2, 1e-2, 1e-2])  # depth measured: 2 mm along the ray
    p = FilterParams(refined_lateral_px=0.7, refined_scale_px=0.9, ok_max_range_sigma_d=0.08)
    colour = refined_covariance(filt, T, K, codebook, p)
    depth = refined_covariance(filt, T, K, codebook, p, measured_depth=True)
    assert np.isclose(colour[2, 2], 0.015 ** 2) and np.isclose(depth[2, 2], 4e-6)
    assert np.isclose(depth[0, 0], (0.7 / 600) ** 2)  # across the ray still the contour's
    # 15 mm along the ray is 0.075 d: still `ok`; the same object at 1.1 m (18 mm, 0.091 d) is not, with depth it is
    assert not too_uncertain(colour, T[:3, 3], 0.2, p)
    T[2, 3] = 1.1
    assert too_uncertain(refined_covariance(filt, T, K, codebook, p), T[:3, 3], 0.2, p)
    assert not too_uncertain(refined_covariance(filt, T, K, codebook, p, measured_depth=True), T[:3, 3], 0.2, p)
    assert not too_uncertain(colour * 100, T[:3, 3], 0.2, FilterParams(ok_max_range_sigma_d=None))


def test_the_range_rule_reads_the_covariance_along_the_ray_it_was_built_about():
    # The covariance is built about the ray through the codebook's reference point (here 1 m straight ahead);
    # the mesh origin sits 0.4 m to the side (a long object), on a ray 22° off. 9.5 mm along the reference ray is
    # 0.095 d (above 0.09 d: not `ok`); read along the origin's ray it would be 8.8 mm, 0.088 d.
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    centre = np.array([-0.4, 0.0, 0.0])
    codebook = SimpleNamespace(center_m=centre, diameter_m=0.1)
    T = pose_matrix(np.eye(3), np.array([0.4, 0.0, 1.0]))  # reference point at (0, 0, 1)
    p = FilterParams(refined_lateral_px=0.3, refined_scale_px=0.285, ok_max_range_sigma_d=0.09)
    tracker = SimpleNamespace(params=p, codebook=codebook, K=K, life=SimpleNamespace(depth_agreement=None))
    cov = np.diag([(5e-4) ** 2, (5e-4) ** 2, 0.0095 ** 2, 1e-4, 1e-4, 1e-4])
    sight = T[:3, 3] + centre
    assert too_uncertain(cov, sight, 0.1, p) and not too_uncertain(cov, T[:3, 3], 0.1, p)
    # published_refined: the contour's range σ at that point is 0.285 px of a 30 px radius, 9.5 mm: `stale`
    _, _, published, status = published_refined(T, cov, "ok", tracker)
    assert np.isclose(published[2, 2], 0.0095 ** 2) and status == "stale"
