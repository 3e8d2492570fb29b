"""Hand-computed cases for every metric of rbpose.evaluation.metrics."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from rbpose.common.geometry import axis_angle_to_matrix
from rbpose.evaluation import metrics as m

I3 = np.eye(3)
Z3 = np.zeros(3)


def rz(deg: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([0.0, 0.0, np.radians(deg)]))


def ring(radius: float = 0.05, n: int = 36, heights: tuple[float, ...] = (-0.02, 0.0, 0.03)) -> np.ndarray:
    """Points on circles about the z axis: the set is invariant under rotations by 360/n degrees about z."""
    a = np.arange(n) * 2 * np.pi / n
    circles = [np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, h)], 1) for h in heights]
    return np.concatenate(circles)


@pytest.fixture(scope="module")
def cube_points() -> np.ndarray:
    """Surface samples of a 0.1 m cube centred at the origin (real trimesh mesh)."""
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    pts, _ = trimesh.sample.sample_surface_even(mesh, 2000, seed=0)
    return np.vstack([pts, mesh.vertices])


def test_identity_gives_zero_errors(cube_points: np.ndarray) -> None:
    t = np.array([0.0, 0.0, 1.0])
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    e = m.pose_errors(cube_points, I3, t, I3, t, K=K, bop=True)
    assert e.add_m == 0.0 and e.adds_m == 0.0 and e.mssd_m == 0.0 and e.mspd_px == 0.0
    assert e.rotation_error_deg == pytest.approx(0.0, abs=1e-6)
    assert e.translation_error_m == 0.0


def test_pure_translation_offset(cube_points: np.ndarray) -> None:
    d = 0.0123
    offset = np.array([3.0, -4.0, 12.0]) / 13.0 * d  # |offset| = d
    t_gt = np.array([0.1, 0.0, 0.8])
    assert m.add_error(cube_points, I3, t_gt + offset, I3, t_gt) == pytest.approx(d, rel=1e-12)
    assert m.translation_error_m(t_gt + offset, t_gt) == pytest.approx(d, rel=1e-12)
    assert m.mssd_error(cube_points, I3, t_gt + offset, I3, t_gt) == pytest.approx(d, rel=1e-12)
    assert m.rotation_error_deg(I3, I3) == pytest.approx(0.0, abs=1e-6)
    # ADD-S never exceeds ADD (the corresponding point is one candidate) and is > 0 here.
    adds = m.adds_error(cube_points, I3, t_gt + offset, I3, t_gt)
    assert 0.0 < adds <= d


def test_rotation_about_axis_add_is_chord_length() -> None:
    pts = ring(radius=0.05, n=36)
    theta = 50.0
    expected = 2 * 0.05 * np.sin(np.radians(theta) / 2)  # every point moves along a chord of radius 0.05
    assert m.add_error(pts, rz(theta), Z3, I3, Z3) == pytest.approx(expected, rel=1e-9)
    assert m.rotation_error_deg(rz(theta), I3) == pytest.approx(theta, abs=1e-6)


def test_symmetric_180_rotation_adds_zero_add_positive() -> None:
    pts = ring(radius=0.04, n=36)  # invariant under 180° about z (36 is even)
    R = rz(180.0)
    t = np.array([0.0, 0.0, 0.7])
    assert m.adds_error(pts, R, t, I3, t) == pytest.approx(0.0, abs=1e-12)
    assert m.add_error(pts, R, t, I3, t) == pytest.approx(2 * 0.04, rel=1e-9)  # diametrically opposite
    assert m.add_or_adds_error(pts, R, t, I3, t, symmetric=True) == pytest.approx(0.0, abs=1e-12)
    assert m.add_or_adds_error(pts, R, t, I3, t, symmetric=False) == pytest.approx(0.08, rel=1e-9)
    assert m.rotation_error_deg(R, I3) == pytest.approx(180.0, abs=1e-6)


def test_mssd_with_discrete_symmetries_of_cube(cube_points: np.ndarray) -> None:
    R = rz(90.0)
    # Without symmetries: the farthest points (corners, radius 0.05·√2 from z) move by a 90° chord = 0.1 m.
    assert m.mssd_error(cube_points, R, Z3, I3, Z3) == pytest.approx(0.1, rel=1e-9)
    syms = m.symmetry_transformations(
        discrete=[np.block([[rz(k * 90.0), np.zeros((3, 1))], [0, 0, 0, 1]]) for k in (1, 2, 3)]
    )
    assert syms.shape == (4, 4, 4)
    assert m.mssd_error(cube_points, R, Z3, I3, Z3, syms) == pytest.approx(0.0, abs=1e-12)


def test_mssd_continuous_symmetry_about_offset_axis() -> None:
    centre = np.array([0.1, -0.05, 0.0])
    pts = ring(radius=0.03, n=720) + centre  # symmetric about the z-parallel line through `centre`
    theta = 37.3
    R = rz(theta)
    t = centre - R @ centre  # rotation about that line
    syms = m.symmetry_transformations(continuous=[(np.array([0.0, 0.0, 2.0]), centre)], continuous_steps=360)
    assert syms.shape == (360, 4, 4)
    assert np.allclose(syms[0], np.eye(4))
    no_sym = m.mssd_error(pts, R, t, I3, Z3)
    assert no_sym == pytest.approx(2 * 0.03 * np.sin(np.radians(theta) / 2), rel=1e-6)
    bound = 2 * 0.03 * np.sin(np.radians(0.3) / 2) + 1e-12  # 37.3° is 0.3° from the sample at 37°
    assert m.mssd_error(pts, R, t, I3, Z3, syms) <= bound


def test_mspd_of_pure_image_shift() -> None:
    # A flat object at depth 1 m moved 1 cm sideways shifts every projected point by fx · 0.01 / 1 = 5 px.
    g = np.linspace(-0.05, 0.05, 5)
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    pts = np.hstack([pts, np.zeros((len(pts), 1))])
    K = np.array([[500.0, 0, 320], [0, 400, 240], [0, 0, 1]])
    t = np.array([0.0, 0.0, 1.0])
    assert m.mspd_error(pts, I3, t + [0.01, 0, 0], I3, t, K) == pytest.approx(5.0, rel=1e-9)
    assert m.mspd_error(pts, I3, t + [0, 0.01, 0], I3, t, K) == pytest.approx(4.0, rel=1e-9)
    # A 3D object: the largest shift is at the nearest points, fx · dx / z_min.
    cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1)).vertices
    assert m.mspd_error(cube, I3, t + [0.01, 0, 0], I3, t, K) == pytest.approx(500 * 0.01 / 0.95, rel=1e-9)


def test_mspd_behind_camera() -> None:
    pts = ring()
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    t = np.array([0.0, 0.0, 1.0])
    assert m.mspd_error(pts, I3, -t, I3, t, K) == float("inf")
    with pytest.raises(m.MetricInputError, match="in front of the camera"):
        m.mspd_error(pts, I3, t, I3, -t, K)


def test_auc_of_constant_errors() -> None:
    for e, n in ((0.03, 1000), (0.0, 10), (0.099, 50)):
        auc = m.auc_ycb(np.full(n, e))
        assert auc == pytest.approx((0.1 - e) / 0.1 * 100, abs=100.0 / n + 1e-9)  # within the convention
        assert auc == pytest.approx(100 * ((0.1 - e) / 0.1 + e / (0.1 * n)), rel=1e-12)  # exact VOCap value


def test_auc_edge_cases() -> None:
    assert m.auc_ycb(np.full(20, 0.1001)) == 0.0
    assert m.auc_ycb([0.2, 5.0, np.inf]) == 0.0
    assert m.auc_ycb(np.zeros(7)) == pytest.approx(100.0)
    assert m.auc_ycb([0.0, np.inf]) == pytest.approx(50.0)  # a missing estimate counts as a failure
    assert np.isnan(m.auc_ycb([]))
    with pytest.raises(m.MetricInputError, match="NaN"):
        m.auc_ycb([0.01, np.nan])
    with pytest.raises(m.MetricInputError, match="negative"):
        m.auc_ycb([-0.01])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.01, 0.02, 0.035, 0.05, 0.0999, 0.1, 0.15, np.inf]), min_size=1, max_size=40))
def test_auc_matches_exact_integral_plus_vocap_term(errors: list[float]) -> None:
    e = np.asarray(errors)
    n = len(e)
    # Exact area under #{e_i <= x}/n on [0, 0.1], integrated on a fine grid independent of the implementation.
    x = np.linspace(0.0, 0.1, 200_001)
    exact = np.trapezoid(m.accuracy_curve(e, x), x) / 0.1 * 100
    kept = e[e <= 0.1]
    vocap_term = (kept.max() / n / 0.1 * 100) if len(kept) else 0.0
    assert m.auc_ycb(e) == pytest.approx(exact + vocap_term, abs=2e-3)


def test_auc_by_object_pooled_versus_mean() -> None:
    out = m.auc_by_object({"a": [0.0], "b": [0.2, 0.2, 0.2]})
    assert out["a"] == pytest.approx(100.0)
    assert out["b"] == 0.0
    assert out["mean_over_objects"] == pytest.approx(50.0)
    assert out["all"] == pytest.approx(25.0)  # 4 frames pooled, one perfect
    with pytest.raises(m.MetricInputError, match="reserved"):
        m.auc_by_object({"all": [0.0]})


def test_accuracy_below_and_curve() -> None:
    e = np.array([0.001, 0.004, 0.006, np.inf])
    assert m.accuracy_below(e, 0.005) == pytest.approx(50.0)
    # Per-frame thresholds (0.1 · diameter of each frame's object).
    assert m.accuracy_below(e, np.array([0.0005, 0.005, 0.01, 1.0])) == pytest.approx(50.0)
    assert np.allclose(m.accuracy_curve(e, np.array([0.0, 0.001, 0.005, 1.0])), [0, 0.25, 0.5, 0.75])
    with pytest.raises(m.MetricInputError, match="thresholds"):
        m.accuracy_below(e, np.ones(3))


def test_rotation_and_translation_errors() -> None:
    Rx180 = axis_angle_to_matrix(np.array([np.pi, 0.0, 0.0]))
    assert m.rotation_error_deg(Rx180, I3) == pytest.approx(180.0, abs=1e-6)
    assert m.rotation_error_deg(rz(30) @ Rx180, rz(-10) @ Rx180) == pytest.approx(40.0, abs=1e-6)
    assert m.translation_error_m([0, 0, 1], [0.03, 0.04, 1]) == pytest.approx(0.05)


def test_symmetry_transformations_are_rigid_products() -> None:
    D = np.eye(4)
    D[:3, :3] = axis_angle_to_matrix(np.array([np.pi, 0.0, 0.0]))
    S = m.symmetry_transformations(discrete=[D], continuous=[(np.array([0, 0, 1.0]), Z3)], continuous_steps=8)
    assert S.shape == (16, 4, 4)
    assert np.allclose(S[0], np.eye(4))
    for T in S:
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, I3) and np.allclose(T[3], [0, 0, 0, 1])
    with pytest.raises(m.MetricInputError, match="at most one"):
        m.symmetry_transformations(continuous=[(np.array([0, 0, 1.0]), Z3)] * 2)


def test_model_diameter() -> None:
    cube = trimesh.creation.box(extents=(0.1, 0.2, 0.2)).vertices
    assert m.model_diameter(cube) == pytest.approx(0.3, rel=1e-12)
    flat = np.array([[0, 0, 0], [0, 0, 0.5], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0.1]])  # no 3D hull
    assert m.model_diameter(flat) == pytest.approx(np.hypot(0.2, 0.5))  # (0, 0, 0.5) to (0.2, 0, 0)


def test_bad_inputs_raise_clear_errors(cube_points: np.ndarray) -> None:
    with pytest.raises(m.MetricInputError, match=r"points must have shape \(P, 3\)"):
        m.add_error(np.zeros((4, 2)), I3, Z3, I3, Z3)
    with pytest.raises(m.MetricInputError, match="not a rotation"):
        m.add_error(cube_points, 2 * I3, Z3, I3, Z3)
    with pytest.raises(m.MetricInputError, match="R_gt contains NaN"):
        m.rotation_error_deg(I3, np.full((3, 3), np.nan))
    with pytest.raises(m.MetricInputError, match=r"t_est must have shape \(3,\)"):
        m.translation_error_m(np.zeros(4), Z3)
    with pytest.raises(m.MetricInputError, match="symmetries"):
        m.mssd_error(cube_points, I3, Z3, I3, Z3, np.eye(4))
    assert issubclass(m.MetricInputError, ValueError)


def test_translation_nees_follows_chi2_when_the_covariance_is_the_errors() -> None:
    rng = np.random.default_rng(0)
    A = np.array([[0.004, 0.0, 0.0], [0.001, 0.002, 0.0], [0.0, 0.003, 0.02]])  # correlated, z widest (m)
    cov = A @ A.T
    t_gt = np.array([0.1, -0.05, 0.9])
    nees = np.array([m.translation_nees(t_gt + A @ rng.standard_normal(3), t_gt, cov) for _ in range(4000)])
    assert abs(np.median(nees) - m.CHI2_3_MEDIAN) < 0.15
    assert abs(np.mean(nees <= m.CHI2_3_95) - 0.95) < 0.015
    # a covariance 4x too wide in variance reads 4x smaller; one without information reads NaN
    wide = m.translation_nees(t_gt + A @ np.ones(3), t_gt, 4.0 * cov)
    assert np.isclose(wide, m.translation_nees(t_gt + A @ np.ones(3), t_gt, cov) / 4.0)
    assert np.isnan(m.translation_nees(t_gt, t_gt, np.zeros((3, 3))))
    assert np.isnan(m.translation_nees(t_gt, t_gt, np.full((3, 3), np.nan)))
    with pytest.raises(m.MetricInputError):
        m.translation_nees(np.array([np.nan, 0.0, 1.0]), t_gt, cov)


def test_rotation_nees_of_a_left_perturbation_about_the_camera_axes() -> None:
    R_gt = axis_angle_to_matrix(np.array([0.4, -0.2, 1.0]))
    e = np.array([0.01, -0.02, 0.005])  # rad, camera frame
    R_est = axis_angle_to_matrix(e) @ R_gt
    cov = np.diag([1e-4, 4e-4, 1e-4])
    assert np.isclose(m.rotation_nees(R_est, R_gt, cov), (0.01 / 0.01) ** 2 + (0.02 / 0.02) ** 2 + (0.005 / 0.01) ** 2)
    assert np.isclose(m.rotation_nees(R_gt, R_gt, cov), 0.0)
    assert np.isnan(m.rotation_nees(R_est, R_gt, np.zeros((3, 3))))


def test_pose_nees_skips_what_it_cannot_judge() -> None:
    R = axis_angle_to_matrix(np.array([0.0, 0.01, 0.0]))
    t, cov = np.array([0.01, 0.0, 1.0]), np.diag([1e-4] * 3 + [1e-4] * 3)
    assert np.allclose(m.pose_nees(R, t, np.eye(3), np.array([0.0, 0.0, 1.0]), cov, symmetric=False), (1.0, 1.0))
    nt, nr = m.pose_nees(R, t, np.eye(3), np.array([0.0, 0.0, 1.0]), cov, symmetric=True)
    assert np.isclose(nt, 1.0) and np.isnan(nr)
    assert all(np.isnan(m.pose_nees(R, t, np.eye(3), t, None, symmetric=False)))
