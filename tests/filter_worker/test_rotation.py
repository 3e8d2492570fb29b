"""Rotation posteriors: diffusion (mass, symmetry, no seam), exact Bayes update, new modes, pruning, modes."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.aae.so3_grid import inplane_rotation
from rbpose.common.geometry import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    pose_matrix,
    quaternion_angle_deg,
    random_rotations,
)
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.rbpf import RBPFTracker
from rbpose.filter_worker.rotation import (
    RotationGraph,
    RotationPosterior,
    correct_rotations,
    joint_and_marginal,
    rotation_ambiguity,
    rotation_statistics,
)
from rbpose.filter_worker.synthetic import SimilarityScores, synthetic_codebook
from tests.filter_worker.filter_fixtures import DT, K, grid_codebook, grid_graph

SIGMA = np.radians(10.0)


def _random_posterior(graph: RotationGraph, s: int, n: int, seed: int) -> RotationPosterior:
    rng = np.random.default_rng(seed)
    support = np.sort(rng.choice(graph.size, s, replace=False))
    prob = rng.random((s, n)) ** 4
    return RotationPosterior(support, prob / prob.sum(axis=0))


@pytest.mark.parametrize("steps", [1, 3])
def test_diffusion_conserves_every_particles_mass(steps):
    graph = grid_graph()
    post = _random_posterior(graph, 300, 20, seed=steps)
    out = graph.diffuse(post, SIGMA, steps)
    np.testing.assert_allclose(out.prob.sum(axis=0), 1.0, atol=1e-12)
    assert out.size > post.size and np.isin(post.support, out.support).all()  # the support dilates
    assert (out.prob >= 0).all()


def test_diffusion_is_symmetric_so_the_uniform_distribution_is_stationary():
    graph = grid_graph()
    m = graph.size
    _, Dt = graph.diffusion_operator(np.arange(m), SIGMA)
    assert abs(Dt - Dt.T).max() < 1e-12
    uniform = RotationPosterior(np.arange(m), np.full((m, 1), 1.0 / m))
    np.testing.assert_allclose(graph.diffuse(uniform, SIGMA, 5).prob, 1.0 / m, rtol=1e-9)


def _euler_grid_codebook(step_deg: float = 15.0):
    """An Euler grid R = Rz(in-plane) · Rx(elevation) · Rz(azimuth): the layout whose azimuth and in-plane
    axes wrap at 360°, where a zero-padded blur on the (az, el, ip) array would leak mass at the seams."""
    angles = np.arange(0.0, 360.0, step_deg)
    elevations = np.arange(step_deg, 180.0, step_deg)
    rows, labels = [], []
    for ip in angles:
        for el in elevations:
            for az in angles:
                tilt = axis_angle_to_matrix(np.array([np.radians(el), 0.0, 0.0]))
                rows.append(inplane_rotation(ip) @ tilt @ inplane_rotation(az))
                labels.append((az, el, ip))
    q = matrix_to_quaternion(np.stack(rows))
    return synthetic_codebook(quaternions=q, k=12), np.array(labels)


def test_diffusion_wraps_across_azimuth_and_inplane_without_a_seam():
    cb, labels = _euler_grid_codebook()
    graph = RotationGraph.from_codebook(cb)
    az, el, ip = labels.T

    def mass_at(post, a, e, i):
        j = np.flatnonzero((az == a) & (el == e) & (ip == i))[0]
        where = np.flatnonzero(post.support == j)
        return float(post.prob[where, 0].sum())

    for start, after, before in [((345.0, 90.0, 90.0), (0.0, 90.0, 90.0), (330.0, 90.0, 90.0)),
                                 ((90.0, 90.0, 345.0), (90.0, 90.0, 0.0), (90.0, 90.0, 330.0))]:
        j0 = np.flatnonzero((az == start[0]) & (el == start[1]) & (ip == start[2]))[0]
        post = graph.diffuse(RotationPosterior.concentrated(1, j0), SIGMA, 2)
        across, inside = mass_at(post, *after), mass_at(post, *before)
        # the rotation one step across the 360° wrap gets as much mass as the one on the near side
        assert across > 0.02 and across == pytest.approx(inside, rel=0.2)
        assert post.prob.sum() == pytest.approx(1.0, abs=1e-12)


def _two_particle_tracker(support, prob):
    params = FilterParams(n_particles=2, rotation_diffusion_deg=0.0, sigma_uv_px=0.0, sigma_z_m=0.0,
                          topk_floor=0.0, support_min_mass=0.0, ess_threshold=0.0,
                          likelihood_sigma=0.05)  # the hand-computed cases below use σ = 0.05
    cb = grid_codebook()
    tracker = RBPFTracker(cb, K, params, np.random.default_rng(0), grid_graph())
    tracker.init_from_pose(pose_matrix(np.eye(3), np.array([0.0, 0.0, 0.8])))
    tracker.rotations = RotationPosterior(support, prob)
    return tracker


def test_particle_weight_is_the_marginal_over_rotations_not_the_max():
    support = np.arange(10, dtype=np.int32)
    prior = np.full((10, 2), 0.1)
    tracker = _two_particle_tracker(support, prior)
    plan = tracker.plan(DT)
    np.testing.assert_array_equal(plan.support, support)
    sims = np.empty((2, 10), dtype=np.float16)
    sims[0] = 0.90  # particle 0: every rotation fairly similar
    sims[1] = 0.50  # particle 1: one rotation perfectly similar, the rest not at all
    sims[1, 0] = 0.95
    result = SimilarityScores(sims, np.zeros((2, 0), np.int32), np.zeros((2, 0), np.float16),
                              sims.astype(np.float32).max(axis=1))
    tracker.update(result)
    w = tracker.particles.weights
    s_max = sims.astype(np.float64).max()  # the frame's best similarity (0.95 in float16)
    L = np.exp(-((sims.astype(np.float64) / s_max - 1.0) ** 2) / (2 * 0.05**2))
    # Max-based weights (max_j L_ij, or max_j L_ij p_ij) prefer particle 1; the marginal prefers particle 0.
    assert L[1].max() > L[0].max() and (L[1] * 0.1).max() > (L[0] * 0.1).max()
    assert w[0] > w[1]
    assert w[0] / w[1] == pytest.approx((L[0] * 0.1).sum() / (L[1] * 0.1).sum(), rel=1e-9)
    # and the rotation posterior is exactly L p̄ normalised
    np.testing.assert_allclose(tracker.rotations.rows[1], (L[1] * 0.1) / (L[1] * 0.1).sum(), rtol=1e-9)


def test_joint_and_correction_are_exact_on_the_support():
    rng = np.random.default_rng(5)
    prior = RotationPosterior(np.arange(6), rng.dirichlet(np.ones(6), size=3).T)
    L = rng.random((6, 3))
    joint, marginal = joint_and_marginal(prior, L.copy())
    np.testing.assert_allclose(marginal, (L * prior.prob).sum(axis=0))
    post = correct_rotations(prior.support, joint, marginal, np.full(3, 1 / 3), np.zeros((3, 0), int), 0.0,
                             100, 0.0, 6)
    np.testing.assert_allclose(post.prob, L * prior.prob / marginal, rtol=1e-12)


def test_global_top_k_entries_enter_the_support_with_the_floor():
    prior = RotationPosterior(np.array([3, 4, 5]), np.array([[0.5, 0.2], [0.5, 0.3], [0.0, 0.5]]))
    joint, marginal = joint_and_marginal(prior, np.ones((3, 2)))
    top = np.array([[40, 3], [41, 5]])
    post = correct_rotations(prior.support, joint, marginal, np.array([0.5, 0.5]), top, 1e-3, 100, 0.0, 50)
    assert {40, 41} <= set(post.support.tolist())
    p40 = post.prob[post.support == 40][0]
    assert p40[0] == pytest.approx(1e-3 / (1 + 1e-3), rel=1e-6) and p40[1] == 0.0
    np.testing.assert_allclose(post.prob.sum(axis=0), 1.0)


def test_pruning_keeps_the_mass_and_the_size_limit():
    rng = np.random.default_rng(6)
    prob = np.full((1000, 4), 1e-9)
    heavy = rng.choice(1000, 50, replace=False)
    prob[heavy] = rng.random((50, 4))
    prob /= prob.sum(axis=0)
    post = RotationPosterior(np.arange(1000), prob)
    w = np.full(4, 0.25)
    cut = post.pruned(w, max_size=100, min_mass=1e-6)
    assert cut.size == 50 and set(cut.support.tolist()) == set(heavy.tolist())
    np.testing.assert_allclose(cut.prob.sum(axis=0), 1.0)
    assert post.prob[heavy].sum(axis=0).min() > 1 - 1e-5  # what was dropped held < 1e-5
    assert post.pruned(w, max_size=10, min_mass=0.0).size == 10


def test_rotation_statistics_split_modes_and_average_the_dominant_one():
    rng = np.random.default_rng(7)
    R = random_rotations(1, rng)[0]
    twin = R @ axis_angle_to_matrix(np.array([0.0, 0.0, np.pi]))  # a 180° symmetric twin
    near = [R @ axis_angle_to_matrix(v) for v in rng.normal(scale=0.05, size=(20, 3))]
    far = [twin @ axis_angle_to_matrix(v) for v in rng.normal(scale=0.05, size=(20, 3))]
    q = matrix_to_quaternion(np.stack(near + far))
    mass = np.concatenate([np.full(20, 0.6 / 20), np.full(20, 0.4 / 20)])
    st = rotation_statistics(q, mass, 300, 30.0, 0.1, 8)
    assert st.modes.shape == (2, 4)
    np.testing.assert_allclose(st.mode_masses, [0.6, 0.4], atol=1e-9)
    assert quaternion_angle_deg(st.mean, matrix_to_quaternion(R)) < 3.0
    assert quaternion_angle_deg(st.modes[1], matrix_to_quaternion(twin)) < 3.0
    # the covariance is the spread of the dominant mode only (~0.05 rad per axis), not of the mixture
    assert np.sqrt(np.diag(st.covariance)).max() < 0.1


def _about(axis, deg: float, base: np.ndarray | None = None) -> np.ndarray:
    """The quaternion (4,) wxyz of ``deg`` about ``axis`` (object frame), after ``base`` (3, 3)."""
    R = axis_angle_to_matrix(np.radians(deg) * np.asarray(axis, np.float64) / np.linalg.norm(axis))
    return matrix_to_quaternion(R if base is None else base @ R)


def test_rotation_ambiguity_is_the_mass_far_from_the_estimate():
    """docs/algorithm.md §10.2: mass within the separation does not count, mass beyond it does (q and -q the
    same rotation); all of it outside the top K is ignored; zero mass is no ambiguity."""
    base = random_rotations(1, np.random.default_rng(0))[0]
    est = matrix_to_quaternion(base)
    near, far = _about([1, 0, 0], 20.0, base), _about([0, 1, 1], 90.0, base)
    q = np.stack([est, near, -far, _about([0, 0, 1], 179.0, base)])
    assert rotation_ambiguity(q, np.array([0.5, 0.3, 0.0, 0.0]), est, 300, 30.0) == 0.0
    assert rotation_ambiguity(q, np.array([0.4, 0.1, 0.5, 0.0]), est, 300, 30.0) == pytest.approx(0.5)
    assert rotation_ambiguity(q, np.array([0.2, 0.2, 0.2, 0.4]), est, 300, 30.0) == pytest.approx(0.6)
    assert rotation_ambiguity(q, np.array([0.2, 0.2, 0.2, 0.4]), est, 2, 30.0) == pytest.approx(2 / 3)
    assert rotation_ambiguity(q, np.zeros(4), est, 300, 30.0) == 0.0
    assert rotation_ambiguity(q[:0], np.zeros(0), est, 300, 30.0) == 0.0


def test_rotation_ambiguity_ignores_turns_about_a_continuous_symmetry_axis():
    """A can turned 120° about its own axis is the same pose; tilted 60° off it, it is not."""
    base = random_rotations(1, np.random.default_rng(1))[0]
    est = matrix_to_quaternion(base)
    sym = {"type": "continuous", "axis": [0.0, 0.0, 2.0]}
    q = np.stack([est, _about([0, 0, 1], 120.0, base), _about([1, 0, 0], 60.0, base)])
    m = np.array([0.5, 0.3, 0.2])
    assert rotation_ambiguity(q, m, est, 300, 30.0, sym) == pytest.approx(0.2)
    assert rotation_ambiguity(q, m, est, 300, 30.0, None) == pytest.approx(0.5)
    assert rotation_ambiguity(q, m, est, 300, 30.0, {"type": "none"}) == pytest.approx(0.5)


def test_rotation_ambiguity_ignores_a_discrete_symmetry():
    """An egg box's two modes 180° apart about its symmetry axis are one pose; a third mode off the axis is not
    (docs/algorithm.md §10.3). Without the symmetry the two modes are the ambiguity the rule refuses."""
    base = random_rotations(1, np.random.default_rng(2))[0]
    est = matrix_to_quaternion(base)
    turn = np.diag([-1.0, -1.0, 1.0])  # 180° about z
    sym = {"type": "discrete", "rotations": [turn.reshape(-1).tolist()]}
    twin = matrix_to_quaternion(base @ turn)  # the object turned by its symmetry
    q = np.stack([est, twin, _about([1, 0, 0], 60.0, base)])
    m = np.array([0.45, 0.45, 0.1])
    assert rotation_ambiguity(q, m, est, 300, 30.0, None) == pytest.approx(0.55)
    assert rotation_ambiguity(q, m, est, 300, 30.0, sym) == pytest.approx(0.1)
