"""Translation motion: noise and drift scale with the real frame interval (frames skipped or re-timed)."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.common.geometry import pose_matrix, quaternion_angle_deg, quaternion_to_matrix
from rbpose.filter_worker.motion import predict_uvz, velocity_from_means
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.rbpf import RBPFTracker
from tests.filter_worker.filter_fixtures import DT, K, grid_codebook, grid_graph


@pytest.mark.parametrize("ratio", [0.25, 1.0, 4.0])
def test_random_walk_noise_grows_with_sqrt_of_the_interval(ratio):
    p = FilterParams(motion_model="random_walk")
    rng = np.random.default_rng(0)
    uvz = np.tile([320.0, 240.0, 1.0], (40000, 1))
    out = predict_uvz(uvz, ratio * p.frame_interval_s, p, rng)
    expected = np.array([p.sigma_uv_px, p.sigma_uv_px, p.sigma_z_m]) * np.sqrt(ratio)
    np.testing.assert_allclose((out - uvz).std(axis=0), expected, rtol=0.03)
    np.testing.assert_allclose((out - uvz).mean(axis=0), 0.0, atol=0.05 * expected.max())


@pytest.mark.parametrize("ratio", [1.0, 3.0])
def test_constant_velocity_drift_is_damped_and_proportional_to_the_interval(ratio):
    p = FilterParams(motion_model="constant_velocity", sigma_uv_px=0.0, sigma_z_m=0.0)
    v = np.array([4.0, -2.0, 0.01])
    rng = np.random.default_rng(0)
    out = predict_uvz(np.array([[100.0, 100.0, 1.0]]), ratio * p.frame_interval_s, p, rng, v)
    np.testing.assert_allclose(out[0] - [100.0, 100.0, 1.0], p.velocity_damping * ratio * v)
    # the velocity estimate is per reference interval, whatever the gap between the two estimates
    np.testing.assert_allclose(velocity_from_means(np.zeros(3), 2 * v, 2 * p.frame_interval_s, p), v)


def test_speed_noise_widens_each_axis_with_the_predicted_displacement_and_nothing_at_rest():
    p = FilterParams(speed_noise=0.5)
    v = np.array([12.0, 0.0, 0.02])  # px, px, m per reference interval
    uvz = np.tile([320.0, 240.0, 1.0], (40000, 1))
    out = predict_uvz(uvz, 2 * p.frame_interval_s, p, np.random.default_rng(0), v)
    base = np.array([p.sigma_uv_px, p.sigma_uv_px, p.sigma_z_m]) * np.sqrt(2.0)
    np.testing.assert_allclose((out - uvz).std(axis=0), np.hypot(base, 0.5 * 2.0 * np.abs(v)), rtol=0.03)
    np.testing.assert_allclose((out - uvz).mean(axis=0), p.velocity_damping * 2.0 * v, atol=0.2)
    off, still = FilterParams(), FilterParams(speed_noise=0.5)
    a = predict_uvz(uvz[:100], DT, off, np.random.default_rng(3), v)
    b = predict_uvz(uvz[:100], DT, still, np.random.default_rng(3), np.zeros(3))
    c = predict_uvz(uvz[:100], DT, off, np.random.default_rng(3), np.zeros(3))
    assert np.array_equal(b, c) and not np.array_equal(a, c)  # at rest the noise is the base noise, bit for bit


def test_random_walk_ignores_velocity_and_depth_is_clipped():
    p = FilterParams(motion_model="random_walk", sigma_z_m=5.0)
    out = predict_uvz(np.tile([0.0, 0.0, 0.1], (1000, 1)), DT, p, np.random.default_rng(1), np.ones(3))
    assert out[:, 2].min() >= p.min_depth_m and out[:, 2].max() <= p.max_depth_m


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan"), float("inf")])
def test_bad_intervals_are_refused(dt):
    with pytest.raises(ValueError, match="dt"):
        predict_uvz(np.zeros((1, 3)) + 1, dt, FilterParams(), np.random.default_rng(0))


def _spread_after(dt: float, n: int = 3000):
    """Particle spread (px) and mean squared rotation offset (deg²) after one plan(dt) from a point pose."""
    cb = grid_codebook()
    tracker = RBPFTracker(cb, K, FilterParams(n_particles=n), np.random.default_rng(0), grid_graph())
    q_start = cb.quaternions[100].astype(np.float64)
    tracker.init_from_pose(pose_matrix(quaternion_to_matrix(q_start), np.array([0.0, 0.0, 0.8])))
    tracker.plan(dt)
    uv_std = float(tracker.particles.uvz[:, :2].std(axis=0).mean())
    rot = tracker.rotations
    ang = quaternion_angle_deg(cb.quaternions[rot.support], q_start)
    mass = rot.weighted(tracker.particles.weights)
    return uv_std, float(np.sum(mass * ang**2)), float(mass.sum())


def test_tracker_prediction_scales_translation_and_rotation_noise_with_the_interval():
    sigma = FilterParams().sigma_uv_px
    uv1, rot1, mass1 = _spread_after(DT)
    _, rot2, mass2 = _spread_after(2 * DT)
    uv4, _, _ = _spread_after(4 * DT)
    assert uv1 == pytest.approx(sigma, rel=0.05)
    assert uv4 == pytest.approx(2 * sigma, rel=0.05)
    # A skipped frame diffuses the rotation twice: about twice the variance, with the mass conserved.
    assert 1.6 < rot2 / rot1 < 2.4
    assert mass1 == pytest.approx(1.0, abs=1e-12) and mass2 == pytest.approx(1.0, abs=1e-12)
