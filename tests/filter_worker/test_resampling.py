"""Systematic resampling keeps the weighted distribution; weights and their failure modes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from rbpose.filter_worker.resampling import (
    WeightError,
    effective_sample_size,
    normalise_log_weights,
    systematic_resample,
)


def test_counts_are_floor_or_ceil_and_unbiased():
    rng = np.random.default_rng(0)
    n = 50
    w = rng.gamma(0.5, size=n)
    w /= w.sum()
    draws = np.stack([np.bincount(systematic_resample(w, rng), minlength=n) for _ in range(2000)])
    assert (draws >= np.floor(n * w) - 1e-9).all() and (draws <= np.ceil(n * w) + 1e-9).all()
    # E[count_i] = N w_i exactly; each count has variance <= 1/4, so the mean of 2000 draws is within
    # ~0.011 (1σ) of N w_i.
    assert np.abs(draws.mean(axis=0) - n * w).max() < 0.06
    # Pooled chi-square against the expected counts (systematic resampling is far tighter than multinomial).
    observed, expected = draws.sum(axis=0), 2000 * n * w
    mask = expected > 0
    chi2 = (((observed - expected) ** 2)[mask] / expected[mask]).sum()
    assert chi2 < stats.chi2.ppf(0.999, mask.sum() - 1)


def test_resampled_particles_keep_weighted_mean_and_variance():
    rng = np.random.default_rng(1)
    x = rng.normal(size=20000)
    w = np.exp(-0.5 * (x - 1.0) ** 2)  # importance weights of N(1, ·) against N(0, 1) samples
    w /= w.sum()
    mean, var = np.sum(w * x), np.sum(w * (x - np.sum(w * x)) ** 2)
    for _ in range(5):
        y = x[systematic_resample(w, rng)]
        assert y.mean() == pytest.approx(mean, abs=0.01)
        assert y.var() == pytest.approx(var, abs=0.01)


def test_zero_weight_particles_are_never_drawn():
    rng = np.random.default_rng(2)
    w = np.array([0.0, 0.3, 0.0, 0.0, 0.7, 0.0])
    for _ in range(200):
        idx = systematic_resample(w, rng)
        assert set(idx.tolist()) <= {1, 4}


class _LargestUniform:
    """A generator whose uniform draw is the largest double below 1: the last pointer is then exactly
    (n - 1 + U) / n == 1.0 after rounding, past an unclamped cumulative sum that ends at 0.99999..."""

    def random(self) -> float:
        return float(np.nextafter(1.0, 0.0))


def test_roundoff_cannot_push_the_last_pointer_past_the_end():
    w = np.full(10, 0.1)  # cumsum ends at 0.9999999999999999
    assert np.cumsum(w)[-1] < 1.0
    idx = systematic_resample(w, _LargestUniform())
    # The last pointer (1.0) must land on the last particle, not one past the end. (The other pointers sit
    # on interval boundaries here, so which neighbour each lands on is decided by round-off.)
    assert idx.shape == (10,) and idx[-1] == 9 and idx.max() == 9
    idx = systematic_resample(np.random.default_rng(3).random(100_000), _LargestUniform(), n=1000)
    assert idx.max() < 100_000


def test_draw_count_and_ess():
    rng = np.random.default_rng(4)
    assert systematic_resample(np.ones(300), rng, n=100).shape == (100,)
    assert effective_sample_size(np.full(8, 1 / 8)) == pytest.approx(8)
    assert effective_sample_size(np.array([1.0, 0, 0])) == pytest.approx(1)


def test_log_weights_normalise_without_underflow():
    w = normalise_log_weights(np.array([-1000.0, -1001.0, -np.inf]))
    assert w.sum() == pytest.approx(1) and w[2] == 0 and w[0] / w[1] == pytest.approx(np.e)


@pytest.mark.parametrize(
    "weights", [np.array([np.nan, 1.0]), np.array([-1.0, 2.0]), np.zeros(3), np.zeros(0), np.ones((2, 2))]
)
def test_bad_weights_raise(weights):
    with pytest.raises(WeightError):
        systematic_resample(weights, np.random.default_rng(0))


def test_all_minus_inf_log_weights_raise():
    with pytest.raises(WeightError, match="-inf"):
        normalise_log_weights(np.full(4, -np.inf))
