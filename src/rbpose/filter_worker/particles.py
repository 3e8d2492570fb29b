"""Translation particles: the sampled half of the filter (docs/algorithm.md §6).

Particle i is an image centre and depth ``uvz[i] = (u px, v px, z m)``; its camera-frame translation is
``t = z · K⁻¹ [u v 1]ᵀ`` (:func:`rbpose.common.geometry.uvz_to_translation`). Weights are kept as
log-weights (``log_w`` (N,) float64, normalised so that ``logsumexp = 0`` after every update), so a frame
in which every likelihood is tiny neither underflows nor loses the ordering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rbpose.common.geometry import uvz_to_translation
from rbpose.filter_worker.resampling import effective_sample_size, normalise_log_weights

__all__ = ["TranslationParticles"]


@dataclass
class TranslationParticles:
    """N translation hypotheses: ``uvz`` (N, 3) float64 (px, px, m) and ``log_w`` (N,) float64."""

    uvz: np.ndarray
    log_w: np.ndarray

    def __post_init__(self) -> None:
        self.uvz = np.asarray(self.uvz, dtype=np.float64)
        self.log_w = np.asarray(self.log_w, dtype=np.float64)
        if self.uvz.ndim != 2 or self.uvz.shape[1] != 3 or self.log_w.shape != (self.uvz.shape[0],):
            raise ValueError(
                f"particles: uvz (N, 3) and log_w (N,) disagree: {self.uvz.shape} vs {self.log_w.shape}"
            )

    @classmethod
    def uniform(cls, uvz: np.ndarray) -> TranslationParticles:
        """Equally weighted particles at ``uvz`` (N, 3)."""
        uvz = np.asarray(uvz, dtype=np.float64)
        return cls(uvz, np.full(uvz.shape[0], -np.log(uvz.shape[0])))

    @property
    def n(self) -> int:
        return int(self.uvz.shape[0])

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights (N,) float64."""
        return normalise_log_weights(self.log_w)

    @property
    def ess(self) -> float:
        """Effective sample size in [1, N]."""
        return effective_sample_size(self.weights)

    def translations(self, K: np.ndarray) -> np.ndarray:
        """Camera-frame translations (N, 3) in metres through intrinsics ``K`` (3, 3)."""
        return uvz_to_translation(self.uvz, K)

    def reweighted(self, log_likelihood: np.ndarray) -> TranslationParticles:
        """Particles with ``log_w += log_likelihood`` (N,), renormalised."""
        log_w = self.log_w + log_likelihood
        m = log_w.max()
        log_w = log_w - (m + np.log(np.exp(log_w - m).sum()))
        return TranslationParticles(self.uvz, log_w)

    def resampled(self, indices: np.ndarray) -> TranslationParticles:
        """Equally weighted copies of the particles ``indices`` (N',)."""
        return TranslationParticles.uniform(self.uvz[indices])

    def moved(self, uvz: np.ndarray) -> TranslationParticles:
        """The same weights at new positions ``uvz`` (N, 3)."""
        return TranslationParticles(uvz, self.log_w)
