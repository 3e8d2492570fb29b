"""The measurement model (filter_worker/likelihood.py) and what a sparse score reply does to an update."""

from __future__ import annotations

import numpy as np
import pytest

from rbpose.filter_worker.likelihood import likelihood_reach, similarity_likelihood
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.particles import TranslationParticles
from rbpose.filter_worker.rbpf import measurement_update
from rbpose.filter_worker.replies import Scores
from rbpose.filter_worker.rotation import RotationPosterior
from rbpose.proto.messages import compact_support, expand_support


@pytest.mark.parametrize("sigma", [0.01, 0.02, 0.05])
@pytest.mark.parametrize("floor", [1e-6, 1e-12])
def test_the_reach_is_where_the_likelihood_falls_to_the_floor(sigma, floor):
    w = likelihood_reach(sigma, floor)
    s_max = 0.97
    at = similarity_likelihood(np.array([(1 - w) * s_max]), s_max, sigma)[0]
    assert at == pytest.approx(floor, rel=1e-9)
    inside = similarity_likelihood(np.array([(1 - 0.99 * w) * s_max]), s_max, sigma)[0]
    assert inside > floor
    assert likelihood_reach(sigma, 0.0) == 0.0


def _update(sims: np.ndarray, dense: np.ndarray, prior: RotationPosterior, p: FilterParams, n_rotations: int,
            s_max: float):
    """The update from support similarities ``sims``; the global top-k and best come from ``dense`` (the worker
    computes them over the whole codebook, whatever form the support similarities travel in)."""
    n = sims.shape[0]
    best = np.maximum(dense.astype(np.float32).max(axis=1), np.float32(s_max))  # the best may lie off the support
    top = np.argsort(-dense.astype(np.float32), axis=1)[:, :8]
    scores = Scores(sims, prior.support[top].astype(np.int64), np.take_along_axis(dense, top, axis=1), best,
                    float(s_max))
    particles = TranslationParticles.uniform(np.column_stack([np.full(n, 320.0), np.full(n, 240.0), np.ones(n)]))
    return measurement_update(particles, prior, scores, p, n_rotations)


@pytest.mark.parametrize("off_support_best", [None, 0.97], ids=["best-on-support", "best-off-support"])
def test_a_sparse_reply_moves_no_weight_and_no_rotation_by_more_than_the_floor(off_support_best):
    """The filter's update from the sparse reply equals the dense one: particle weights to 1e-9 (the floor is
    1e-12 of the best support likelihood), the rotation posterior's mass to 1e-9, the same informative flag —
    also when the frame's best similarity lies off the support (fast motion: every row underflows and the
    update runs in the log domain, where only likelihood ratios within the support count)."""
    rng = np.random.default_rng(3)
    n, s, m = 100, 2000, 5000
    support = np.sort(rng.choice(m, s, replace=False)).astype(np.int32)
    prior = RotationPosterior(support, rng.dirichlet(np.full(s, 0.3), size=n).T)
    # Rows like a tracking reply: a peak around a few rotations, a spread of particles in quality.
    quality = rng.uniform(0.80, 0.97, n) if off_support_best is None else rng.uniform(0.45, 0.60, n)
    sims = quality[:, None] * (1 - rng.gamma(2.0, 0.08, (n, s)))
    sims = np.clip(sims, -1, 1).astype(np.float16)
    s_max = float(sims.max()) if off_support_best is None else off_support_best
    p = FilterParams()
    w = likelihood_reach(p.likelihood_sigma, p.reply_likelihood_floor)
    fields = compact_support(sims, s_max, w)
    assert fields is not None and fields["kept_cols"].size < 0.5 * sims.size
    sparse = expand_support(fields["support_size"], fields["kept_counts"], fields["kept_cols"], fields["kept_sims"])
    assert not np.array_equal(sparse, sims)

    dense_particles, dense_rot, dense_info = _update(sims, sims, prior, p, m, s_max)
    sparse_particles, sparse_rot, sparse_info = _update(sparse, sims, prior, p, m, s_max)
    assert dense_info == sparse_info
    assert np.abs(dense_particles.weights - sparse_particles.weights).max() < 1e-9
    mass_dense = dict(zip(dense_rot.support.tolist(), dense_rot.prob @ dense_particles.weights, strict=True))
    mass_sparse = dict(zip(sparse_rot.support.tolist(), sparse_rot.prob @ sparse_particles.weights, strict=True))
    for j in set(mass_dense) | set(mass_sparse):
        assert abs(mass_dense.get(j, 0.0) - mass_sparse.get(j, 0.0)) < 1e-9, j
