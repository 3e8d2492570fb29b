"""Weights and resampling of a particle set (docs/algorithm.md §9).

Weights are carried as log-weights (``log_w`` (N,) float64) and normalised by max-subtraction, so a frame in
which every likelihood is tiny does not underflow. Resampling is the systematic (low-variance) scheme: one
uniform draw, N evenly spaced pointers into the cumulative weights. Each particle i is copied
``floor(N w_i)`` or ``ceil(N w_i)`` times, which keeps the weighted distribution with the least added noise.

>>> rng = np.random.default_rng(0)
>>> systematic_resample(np.array([0.5, 0.0, 0.5]), rng)
array([0, 2, 2])
"""

from __future__ import annotations

import numpy as np

__all__ = ["normalise_log_weights", "effective_sample_size", "systematic_resample", "WeightError"]


class WeightError(ValueError):
    """Weights that cannot be normalised (NaN, negative, all zero, wrong shape)."""


def normalise_log_weights(log_w: np.ndarray) -> np.ndarray:
    """Normalised weights (N,) float64 summing to 1 from log-weights (N,) (``-inf`` allowed, not all)."""
    log_w = np.asarray(log_w, dtype=np.float64)
    if log_w.ndim != 1 or log_w.shape[0] == 0:
        raise WeightError(f"log-weights must be a non-empty (N,) array, got shape {log_w.shape}")
    if np.isnan(log_w).any() or np.isposinf(log_w).any():
        raise WeightError("log-weights contain NaN or +inf")
    m = log_w.max()
    if not np.isfinite(m):
        raise WeightError("all log-weights are -inf (every particle has zero weight)")
    w = np.exp(log_w - m)
    return w / w.sum()


def effective_sample_size(weights: np.ndarray) -> float:
    """Kish's ESS = 1 / Σ w_i² of normalised weights (N,); between 1 and N."""
    w = np.asarray(weights, dtype=np.float64)
    return float(1.0 / np.dot(w, w))


def systematic_resample(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Indices (n,) int64 of particles drawn by systematic resampling from ``weights`` (N,).

    ``weights`` are non-negative (normalised here); ``n`` defaults to N. The pointers are
    ``(U + k) / n``, k = 0..n-1, U ~ U[0, 1); the cumulative sum's last entry is clamped to exactly 1 so
    round-off can never push a pointer past the end (the bug of common implementations).
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] == 0:
        raise WeightError(f"weights must be a non-empty (N,) array, got shape {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any():
        raise WeightError("weights must be finite and non-negative")
    total = w.sum()
    if total <= 0:
        raise WeightError("weights sum to zero")
    n = w.shape[0] if n is None else int(n)
    if n < 1:
        raise WeightError(f"number of draws must be positive, got {n}")
    cumulative = np.cumsum(w / total)
    cumulative[-1] = 1.0
    pointers = (rng.random() + np.arange(n)) / n
    # side="right": a pointer equal to a boundary belongs to the next particle, so zero-weight particles
    # (empty intervals) are never drawn.
    idx = np.searchsorted(cumulative, pointers, side="right")
    return np.minimum(idx, w.shape[0] - 1)
