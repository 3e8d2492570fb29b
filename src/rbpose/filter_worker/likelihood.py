"""The measurement model: similarity → likelihood (docs/algorithm.md §8).

For particle i and codebook rotation j the scorer returns the cosine similarity S_ij of the particle's RoI
code and the rotation's code. The likelihood is

    L_ij = exp(-(S_ij / S_max - 1)² / (2σ²)),    S_max = the frame's best similarity,

so only *relative* similarities matter and the best hypothesis of the frame has L = 1.

Similarities arrive as float16 (the wire format). A float16 has only 65,536 bit patterns, so L is computed
once per frame for all of them (:func:`likelihood_table`) and the (N, S) matrix is a table look-up; the
table also maps NaN, ±inf and values outside [-1, 1] to NaN, so a corrupt reply shows up as a NaN sum and is
rejected without a separate scan. Small matrices (and other float dtypes) take the direct formula, which is
cheaper than filling a table below ~32k similarities.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SIMILARITY_LIMIT",
    "LIKELIHOOD_FLUSH",
    "likelihood_table",
    "similarity_likelihood",
    "log_similarity_likelihood",
    "likelihood_reach",
    "depth_log_likelihood",
]

SIMILARITY_LIMIT = 1.001  # cosine similarities beyond ±this are invalid (float16 rounding allowed)
LIKELIHOOD_FLUSH = 1e-150  # likelihoods below this are 0 (rows left all-zero are redone in log space)

# Every float16 bit pattern as float64, computed once.
_F16_VALUES = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float64)
_F16_VALID_CODES = np.flatnonzero(np.isfinite(_F16_VALUES) & (np.abs(_F16_VALUES) <= SIMILARITY_LIMIT))
_F16_VALID_VALUES = _F16_VALUES[_F16_VALID_CODES]
_TABLE_MIN_SIZE = 1 << 15  # below this many similarities the direct formula is cheaper than a table


def _check(s_max: float, sigma: float) -> None:
    if not np.isfinite(s_max) or s_max <= 0:
        raise ValueError(f"S_max must be a positive finite similarity, got {s_max!r}")
    if not np.isfinite(sigma) or sigma <= 0:
        raise ValueError(f"likelihood sigma must be positive, got {sigma!r}")


def likelihood_table(s_max: float, sigma: float) -> np.ndarray:
    """L for every float16 bit pattern (65536,) float64; NaN where the pattern is not a valid similarity."""
    _check(s_max, sigma)
    x = _F16_VALID_VALUES / s_max - 1.0
    table = np.full(1 << 16, np.nan)
    values = np.exp(x * x * (-0.5 / (sigma * sigma)))
    values[values < LIKELIHOOD_FLUSH] = 0.0  # keep L · p normal (see rotation._FLUSH)
    table[_F16_VALID_CODES] = values
    return table


def similarity_likelihood(sims: np.ndarray, s_max: float, sigma: float) -> np.ndarray:
    """Likelihoods (same shape, C-contiguous) float64 of similarities ``sims`` (any layout, e.g. a transposed
    view); NaN marks invalid similarities."""
    sims = np.asarray(sims)
    if sims.dtype == np.float16 and sims.size >= _TABLE_MIN_SIZE:
        # take() with uint16 indices is ~8x slower than converting them to intp first.
        codes = np.ascontiguousarray(sims).view(np.uint16).astype(np.intp)
        return likelihood_table(s_max, sigma).take(codes)
    _check(s_max, sigma)
    s = np.asarray(sims, dtype=np.float64, order="C")
    with np.errstate(invalid="ignore", over="ignore"):
        x = s / s_max - 1.0
        out = np.exp(x * x * (-0.5 / (sigma * sigma)))
    out[out < LIKELIHOOD_FLUSH] = 0.0
    bad = ~(np.abs(s) <= SIMILARITY_LIMIT)  # NaN compares False: caught too
    if bad.any():
        out[bad] = np.nan
    return out


def likelihood_reach(sigma: float, floor: float) -> float:
    """The relative drop w = 1 − S/S_max beyond which L < ``floor`` (docs/algorithm.md §8.1):
    w = σ √(2 ln(1/floor)); 0 when ``floor`` is 0 (nothing is out of reach)."""
    if floor <= 0:
        return 0.0
    return float(sigma * np.sqrt(2.0 * np.log(1.0 / floor)))


def log_similarity_likelihood(sims: np.ndarray, s_max: float, sigma: float) -> np.ndarray:
    """log L (same shape) float64, for rows where every L underflows to 0."""
    _check(s_max, sigma)
    x = np.asarray(sims, dtype=np.float64) / s_max - 1.0
    return x * x * (-0.5 / (sigma * sigma))


def depth_log_likelihood(scores: np.ndarray, sigma: float) -> np.ndarray:
    """log L (N,) float64 of particles' depth scores ``scores`` (N,) in [0, 1] (docs/algorithm.md §18):
    ``-(D / D_max - 1)² / (2σ²)`` relative to the frame's best D_max; 0 (no information) for a particle without
    a score (negative: its RoI had no depth reading) and for every particle when no score exceeds 0.01."""
    if not np.isfinite(sigma) or sigma <= 0:
        raise ValueError(f"depth sigma must be positive, got {sigma!r}")
    d = np.asarray(scores, dtype=np.float64)
    out = np.zeros(d.shape)
    have = d >= 0
    if not have.any():
        return out
    d_max = float(d[have].max())
    if d_max <= 0.01:
        return out
    x = d[have] / d_max - 1.0
    out[have] = x * x * (-0.5 / (sigma * sigma))
    return out
