"""Rotation posteriors on a codebook: the Rao-Blackwellised half of the filter (docs/algorithm.md §6–8, §10).

Every translation particle i carries a discrete distribution p_i(R_j) over the codebook rotations. Almost
all of the M codebook entries have negligible probability, so a track keeps a **sparse support**: one shared
set of codebook indices ``support`` (S,) and a dense probability matrix ``prob`` (S, N) (rotation-major)
whose columns sum to 1 (:class:`RotationPosterior`). Everything below is exact on the support:

- **diffusion** (the rotation motion model, :class:`RotationGraph`): each rotation keeps part of its mass and
  sends the rest to its neighbours on the codebook's neighbour graph with Gaussian weights in the geodesic
  angle. The graph is symmetrised and the kernel normalised by one global constant, so the operator is
  symmetric and doubly stochastic: mass is conserved exactly, the uniform distribution is stationary (no
  drift towards densely connected rotations) and there is no seam — neighbours are found in quaternion space
  with ``q ≡ -q``, so azimuth and in-plane angles wrap by construction. Diffusion grows the support by the
  neighbours of its members, so no mass ever leaves it.
- **update**: ``p_i ∝ L_ij p̄_i(R_j)`` and the particle's marginal likelihood ``Σ_j L_ij p̄_i(R_j)``.
- **new modes**: the scorer's global top-k entries of particle i enter the support with at least a floor
  probability, so a mode the prior had missed (after an occlusion, a symmetric twin) can grow.
- **pruning**: the support is cut to the rotations holding the weight-summed mass.

The estimate side (:func:`rotation_statistics`) splits the K most probable rotations into modes (several for
a symmetric object), averages the dominant one with the Markley quaternion mean and measures its spread in
the tangent space; :func:`rotation_ambiguity` measures how much of that mass lies far from the estimate
(another pose the image could be, not a symmetric twin of it: docs/algorithm.md §10.2).

The codebook is anything with the attributes of :class:`CodebookView` (``rbpose.aae.codebook
.RotationCodebook`` is one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from rbpose.common.geometry import (
    markley_mean,
    normalize_quaternion,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_matrix,
)
from rbpose.common.symmetry import symmetric_angle_deg

# Probabilities and kernel weights below this are set to 0. It keeps every product of two stored values a
# normal float64 (> 2.2e-308): denormal arithmetic is ~50x slower on x86 and would stall the filter.
_FLUSH = 1e-150
_KERNELS_KEPT = 4  # diffusion widths whose full kernel table a graph keeps (M × W float64 each)

__all__ = [
    "CodebookView",
    "RotationGraph",
    "RotationPosterior",
    "joint_and_marginal",
    "correct_rotations",
    "RotationStatistics",
    "rotation_statistics",
    "quaternion_log",
    "rotation_ambiguity",
]


class CodebookView(Protocol):
    """What the filter needs of a rotation codebook (docs/CONTRACTS.md).

    ``quaternions`` (M, 4) wxyz allocentric; ``neighbours`` (M, k) int indices of each rotation's nearest
    rotations; the reference view geometry ``d_render_m`` (m), ``f_ref_px`` (px), ``crop_side_px`` (px);
    ``spacing_deg`` the grid spacing. Optional: ``diameter_m`` (m), the object's diameter, from which a detector
    box gives the initial depth (:func:`rbpose.common.roi.box_depth`; without it the old crop = box rule).
    """

    quaternions: np.ndarray
    neighbours: np.ndarray
    d_render_m: float
    f_ref_px: float
    crop_side_px: float
    spacing_deg: float


class RotationGraph:
    """The symmetric neighbour graph of a codebook and its diffusion operator.

    Built once per codebook (a few ms for M = 15,000). ``neighbours`` (M, 1 + d) int64 lists each rotation
    itself first, then its graph neighbours, padded with itself; ``theta2`` (M, 1 + d) the squared geodesic
    angles (rad²), ``inf`` on padding. ``spacing_rad`` is the median nearest-neighbour angle.
    """

    def __init__(self, quaternions: np.ndarray, neighbours: np.ndarray, reference_sigma_deg: float = 10.0):
        q = np.asarray(quaternions, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 4 or q.shape[0] < 1 or not np.isfinite(q).all():
            raise ValueError(f"codebook quaternions must be a finite (M, 4) array, got shape {q.shape}")
        self.quaternions = normalize_quaternion(q)
        m = q.shape[0]
        nb = np.asarray(neighbours)
        if nb.ndim != 2 or nb.shape[0] != m or not np.issubdtype(nb.dtype, np.integer):
            raise ValueError(f"codebook neighbours must be integer (M={m}, k), got {nb.dtype}{nb.shape}")
        if nb.size and (nb.min() < 0 or nb.max() >= m):
            raise ValueError(f"codebook neighbour indices must lie in [0, {m})")
        rows = np.repeat(np.arange(m), nb.shape[1])
        cols = nb.ravel().astype(np.int64)
        keep = rows != cols
        rows, cols = rows[keep], cols[keep]
        # Symmetrise: j ~ n if either lists the other (kNN lists are not symmetric).
        both = (np.concatenate([rows, cols]), np.concatenate([cols, rows]))
        adj = sp.csr_matrix((np.ones(2 * rows.size), both), shape=(m, m))
        adj.sum_duplicates()
        degree = np.diff(adj.indptr)
        width = 1 + (int(degree.max()) if degree.size else 0)
        padded = np.repeat(np.arange(m)[:, None], width, axis=1)
        slot = np.arange(adj.indices.size) - np.repeat(adj.indptr[:-1], degree)
        padded[np.repeat(np.arange(m), degree), 1 + slot] = adj.indices
        dots = np.abs(np.einsum("md,mkd->mk", self.quaternions, self.quaternions[padded]))
        theta = 2.0 * np.arccos(np.clip(dots, 0.0, 1.0))
        theta2 = theta * theta
        theta2[:, 1:][np.arange(1, width)[None, :] > degree[:, None]] = np.inf
        theta2[:, 0] = 0.0
        self.neighbours = padded
        self.theta2 = theta2
        self.size = m
        nearest = np.sqrt(theta2[:, 1:].min(axis=1)) if width > 1 else np.array([np.nan])
        finite = nearest[np.isfinite(nearest)]
        self.spacing_rad = float(np.median(finite)) if finite.size else math.radians(10.0)
        self._norm_cache: dict[float, float] = {}
        self._kernel_cache: dict[float, np.ndarray] = {}
        self.reference_sigma_rad = math.radians(reference_sigma_deg)

    @classmethod
    def from_codebook(cls, codebook: CodebookView, reference_sigma_deg: float = 10.0) -> RotationGraph:
        return cls(codebook.quaternions, codebook.neighbours, reference_sigma_deg)

    def kernel_norm(self, sigma_rad: float) -> float:
        """One global normaliser c ≥ max_j (1 + Σ_n W_jn) for kernels of width ≤ ``sigma_rad`` (cached).

        The kernel weight grows with σ, so the constant of the reference σ bounds every narrower kernel.
        """
        key = max(float(sigma_rad), self.reference_sigma_rad)
        c = self._norm_cache.get(key)
        if c is None:
            w = np.exp(self.theta2[:, 1:] * (-0.5 / (key * key)))
            c = 1.0 + float(w.sum(axis=1).max()) if w.size else 1.0
            self._norm_cache[key] = c
        return c

    def _kernel(self, sigma_rad: float) -> np.ndarray:
        """``exp(−θ² / 2σ²)`` (M, W) of every rotation's neighbour slots, computed once per σ (a few σ kept) and
        gathered for each step's support: the same values as computing them on the support."""
        key = float(sigma_rad)
        k = self._kernel_cache.get(key)
        if k is None:
            if len(self._kernel_cache) >= _KERNELS_KEPT:
                self._kernel_cache.pop(next(iter(self._kernel_cache)))
            k = self._kernel_cache[key] = np.exp(self.theta2 * (-0.5 / (key * key)))
        return k

    def diffusion_operator(
        self, support: np.ndarray, sigma_rad: float, fraction: float = 1.0
    ) -> tuple[np.ndarray, sp.csc_matrix]:
        """The diffusion restricted to ``support`` (S,): (new support (S',) int32 sorted, Dᵀ (S', S) CSC).

        Column j of ``Dᵀ`` says where rotation ``support[j]`` sends its mass; each column sums to 1, so
        ``p̄ = Dᵀ @ p`` maps distributions (S, N) on the support to distributions (S', N) on the dilated
        support (the support and all its neighbours), conserving every particle's mass exactly.

        ``fraction`` in (0, 1] makes it a *lazy* step: every weight sent to a neighbour is scaled by it (the
        rest stays), ``D_f = (1 − f) I + f D``. Its spread (the variance of the displacement of a mass unit)
        is exactly ``f`` times that of the full step — a narrower Gaussian kernel is not: on a grid as coarse
        as the kernel (10° here) its neighbour weights ``exp(−θ² / 2σ²)`` fall faster than σ², and half the
        variance per step realised 0.36 of it, a quarter 0.07. Still symmetric and doubly stochastic.
        """
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"diffusion fraction must be in (0, 1], got {fraction!r}")
        support = np.asarray(support, dtype=np.int64)
        nbr = self.neighbours[support]  # (S, W): self first, padding points at self with weight 0
        w = self._kernel(sigma_rad)[support]
        w *= fraction / self.kernel_norm(sigma_rad)
        w[w < _FLUSH] = 0.0
        w[:, 0] = 1.0 - w[:, 1:].sum(axis=1)
        mask = np.zeros(self.size, dtype=bool)
        mask[nbr] = True
        new_support = np.flatnonzero(mask).astype(np.int32)
        lut = np.empty(self.size, dtype=np.int64)
        lut[new_support] = np.arange(new_support.size)
        width = nbr.shape[1]
        indptr = np.arange(0, support.size * width + 1, width)
        # Padding repeats the column's own row index with weight 0; duplicates are summed by the product.
        Dt = sp.csc_matrix((w.ravel(), lut[nbr].ravel(), indptr), shape=(new_support.size, support.size))
        return new_support, Dt

    def diffuse(
        self, posterior: RotationPosterior, sigma_rad: float, steps: int = 1, fraction: float = 1.0
    ) -> RotationPosterior:
        """``posterior`` after ``steps`` diffusion steps of width ``sigma_rad`` each, lazy by ``fraction`` (see
        :meth:`diffusion_operator`; σ = 0 or fraction 0: unchanged)."""
        if sigma_rad <= 0 or steps < 1 or fraction <= 0:
            return posterior
        support, prob = posterior.support, posterior.prob
        for _ in range(steps):
            support_new, Dt = self.diffusion_operator(support, sigma_rad, fraction)
            prob = Dt @ prob
            support = support_new
        return RotationPosterior(support, prob)

    def nearest(self, quaternions: np.ndarray) -> np.ndarray:
        """Index (...,) of the codebook rotation nearest to each quaternion (..., 4) wxyz (``q ≡ -q``)."""
        q = np.asarray(quaternions, dtype=np.float64)
        return np.argmax(np.abs(q.reshape(-1, 4) @ self.quaternions.T), axis=1).reshape(q.shape[:-1])


@dataclass
class RotationPosterior:
    """Per-particle rotation distributions on a shared sparse support.

    ``support`` (S,) int32 distinct codebook indices; ``prob`` (S, N) float64 C-contiguous with
    ``prob[j, i] = p_i(R_support[j])``, every column summing to 1. The layout is rotation-major so that the
    sparse diffusion, the pruning and the weighted sums read each rotation's N particle probabilities as
    one contiguous vector; :attr:`rows` gives the (N, S) per-particle view.
    """

    support: np.ndarray
    prob: np.ndarray

    def __post_init__(self) -> None:
        self.support = np.asarray(self.support, dtype=np.int32)
        self.prob = np.ascontiguousarray(self.prob, dtype=np.float64)
        if self.support.ndim != 1 or self.prob.ndim != 2 or self.prob.shape[0] != self.support.shape[0]:
            raise ValueError(
                f"rotation posterior: support (S,) and prob (S, N) disagree: "
                f"{self.support.shape} vs {self.prob.shape}"
            )

    @classmethod
    def concentrated(cls, n_particles: int, index: int) -> RotationPosterior:
        """Every particle certain of codebook rotation ``index``."""
        return cls(np.array([index], dtype=np.int32), np.ones((1, n_particles)))

    @property
    def n_particles(self) -> int:
        return int(self.prob.shape[1])

    @property
    def size(self) -> int:
        return int(self.support.shape[0])

    @property
    def rows(self) -> np.ndarray:
        """(N, S) view: row i is particle i's distribution over the support."""
        return self.prob.T

    def copy(self) -> RotationPosterior:
        return RotationPosterior(self.support.copy(), self.prob.copy())

    def resampled(self, indices: np.ndarray) -> RotationPosterior:
        """Distributions copied with the resampled particles ``indices`` (N',)."""
        return RotationPosterior(self.support, self.prob.take(indices, axis=1))

    def weighted(self, weights: np.ndarray) -> np.ndarray:
        """The weight-summed distribution Σ_i w_i p_i (S,) for normalised particle weights (N,)."""
        return self.prob @ np.asarray(weights, dtype=np.float64)

    def on_support(self, support: np.ndarray, fallback: RotationPosterior) -> RotationPosterior:
        """These distributions expressed on ``support`` (S',) int32 distinct indices: mass off it is dropped and
        each column renormalised; a particle left with no mass on it takes its column of ``fallback`` (a
        posterior on that same ``support``)."""
        support = np.asarray(support, dtype=np.int32)
        prob = np.zeros((support.size, self.n_particles))
        if support.size:
            order = np.argsort(support, kind="stable")
            pos = np.minimum(np.searchsorted(support[order], self.support), support.size - 1)
            hit = support[order][pos] == self.support
            prob[order[pos[hit]]] = self.prob[hit]
        mass = prob.sum(axis=0)
        empty = ~(mass > 0)
        if empty.any():
            prob[:, empty] = fallback.prob[:, empty]
            mass[empty] = prob[:, empty].sum(axis=0)
        return RotationPosterior(support.copy(), prob / mass)

    def pruned(self, weights: np.ndarray, max_size: int, min_mass: float) -> RotationPosterior:
        """Support cut to the ≤ ``max_size`` rotations of largest weight-summed mass, each ≥ ``min_mass``;
        distributions renormalised (see :func:`correct_rotations`)."""
        return _pruned(self.support, self.prob.copy(), self.weighted(weights), max_size, min_mass)


def joint_and_marginal(prior: RotationPosterior, likelihood: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``J[j, i] = L_ij p̄_i(R_j)`` (S, N) and each particle's marginal ``Σ_j J[j, i]`` (N,).

    ``likelihood`` (S, N) is overwritten with J (it is a per-frame temporary). NaNs in it propagate into
    the marginal, which is how the caller detects a corrupt reply.
    """
    joint = np.multiply(likelihood, prior.prob, out=likelihood)
    return joint, joint.sum(axis=0)


def correct_rotations(
    support: np.ndarray,
    joint: np.ndarray,
    marginal: np.ndarray,
    weights: np.ndarray,
    top_idx: np.ndarray,
    floor: float,
    max_size: int,
    min_mass: float,
    n_rotations: int,
) -> RotationPosterior:
    """The rotation posterior after a measurement: ``p_i = J[:, i] / marginal_i``, then

    1. every particle's global top-k entries ``top_idx`` (N, k) get at least probability ``floor`` (entries
       not on the support are appended), so modes the prior missed can grow;
    2. the support is cut to the ≤ ``max_size`` rotations of largest mass under the updated particle
       ``weights`` (N,), dropping those below ``min_mass``;
    3. distributions are renormalised (a particle left without mass — negligible weight — gets the
       weight-summed distribution).

    Works in the joint's scale (floor · marginal) so that normalisation happens once. ``joint`` (S, N) is
    consumed; ``marginal`` must be positive.
    """
    top_idx = np.asarray(top_idx, dtype=np.int64)
    n = joint.shape[1]
    if top_idx.size and floor > 0:
        lut = np.full(n_rotations, -1, dtype=np.int64)
        lut[support] = np.arange(support.size)
        pos = lut[top_idx]
        missing = pos < 0
        if missing.any():
            new = np.unique(top_idx[missing])
            lut[new] = support.size + np.arange(new.size)
            support = np.concatenate([support, new.astype(np.int32)])
            joint = np.concatenate([joint, np.zeros((new.size, n))])
            pos = lut[top_idx]
        cols = np.broadcast_to(np.arange(n)[:, None], pos.shape)
        joint[pos, cols] = np.maximum(joint[pos, cols], floor * marginal[:, None])
    mass = joint @ (np.asarray(weights, dtype=np.float64) / marginal)
    return _pruned(support, joint, mass, max_size, min_mass)


def _pruned(support: np.ndarray, prob: np.ndarray, mass: np.ndarray, max_size: int, min_mass: float
            ) -> RotationPosterior:
    """Keep the ≤ max_size heaviest rotations with mass ≥ min_mass (at least one); normalise columns of
    ``prob`` (S, N) (consumed; any positive scale per column)."""
    total = mass.sum()
    rel = mass / total if total > 0 else np.full(mass.size, 1.0 / mass.size)
    keep = (rel >= min_mass) & (rel > 0)  # rotations without mass are dropped even when min_mass is 0
    if keep.sum() > max_size:
        keep = np.zeros(mass.size, dtype=bool)
        keep[np.argpartition(-rel, max_size - 1)[:max_size]] = True
    if not keep.any():
        keep[np.argmax(rel)] = True
    if not keep.all():
        prob, support, rel = prob[keep], support[keep], rel[keep]
    col = prob.sum(axis=0)
    empty = ~(col > 0)
    if empty.any():
        prob[:, empty] = (rel / rel.sum())[:, None]
        col[empty] = 1.0
    prob /= col
    np.copyto(prob, 0.0, where=prob < _FLUSH)
    return RotationPosterior(support, prob)


def quaternion_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) in radians of unit quaternions (..., 4) wxyz (shortest, ``q ≡ -q``)."""
    q = normalize_quaternion(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return v * np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)


@dataclass
class RotationStatistics:
    """Summary of a weight-summed rotation distribution (allocentric).

    ``mean`` (4,) wxyz Markley mean of the dominant mode; ``covariance`` (3, 3) rad² of its rotation vectors
    ``log(q_j ⊗ mean⁻¹)`` (left perturbation, axes of the frame the quaternions map into); ``modes`` (K, 4)
    and ``mode_masses`` (K,) all modes holding ≥ the minimum mass, dominant first (masses as fractions of
    the top-K mass).
    """

    mean: np.ndarray
    covariance: np.ndarray
    modes: np.ndarray
    mode_masses: np.ndarray


def rotation_statistics(
    quaternions: np.ndarray,
    masses: np.ndarray,
    top_k: int,
    separation_deg: float,
    min_mode_mass: float,
    max_modes: int,
    quantisation_rad: float = 0.0,
) -> RotationStatistics:
    """Modes, mean and spread of the ``top_k`` most probable rotations.

    ``quaternions`` (S, 4) wxyz of the support, ``masses`` (S,) their weight-summed probabilities. Seeds are
    picked greedily (most probable rotation not within ``separation_deg`` of an earlier seed); every top-K
    rotation joins its nearest seed. The estimate is the Markley mean of the dominant mode, so the two
    halves of a symmetric object's posterior are never averaged into a pose that is neither.
    ``quantisation_rad``: grid spacing; (spacing²/12) is added per axis so a single-entry posterior does not
    report zero uncertainty.
    """
    q = np.asarray(quaternions, dtype=np.float64)
    mass = np.asarray(masses, dtype=np.float64)
    top = _top_k(mass, top_k)
    k = top.size
    top = top[np.argsort(-mass[top], kind="stable")]
    qt, wt = q[top], mass[top]
    total = wt.sum()
    if not total > 0:
        wt = np.full(k, 1.0 / k)
        total = 1.0
    cos_sep = math.cos(math.radians(separation_deg) / 2.0)
    seeds: list[int] = [0]
    best_dot = np.abs(qt @ qt[0])
    while len(seeds) < max_modes:
        far = best_dot < cos_sep
        if not far.any():
            break
        nxt = int(np.flatnonzero(far)[0])  # top is sorted by mass: the first far entry is the heaviest
        seeds.append(nxt)
        best_dot = np.maximum(best_dot, np.abs(qt @ qt[nxt]))
    dots = np.abs(qt @ qt[seeds].T)  # (K, n_seeds)
    label = np.argmax(dots, axis=1)
    cluster_mass = np.bincount(label, weights=wt, minlength=len(seeds)) / total
    order = np.argsort(-cluster_mass, kind="stable")
    reported = [c for c in order if cluster_mass[c] >= min_mode_mass] or [order[0]]
    if reported[0] != order[0]:
        reported.insert(0, order[0])
    means = [markley_mean(qt[label == c], wt[label == c]) for c in reported]
    dominant = means[0]
    members = label == order[0]
    delta = quaternion_log(quaternion_multiply(qt[members], quaternion_conjugate(dominant)[None, :]))
    wm = wt[members] / wt[members].sum()
    cov = (delta * wm[:, None]).T @ delta + np.eye(3) * (quantisation_rad**2 / 12.0)
    return RotationStatistics(dominant, cov, np.stack(means), cluster_mass[reported])


def rotation_ambiguity(
    quaternions: np.ndarray,
    masses: np.ndarray,
    estimate: np.ndarray,
    top_k: int,
    separation_deg: float,
    symmetry: dict | None = None,
) -> float:
    """The share of the ``top_k`` most probable rotations' mass farther than ``separation_deg`` from the
    estimate (docs/algorithm.md §10.2): 0 for a posterior with one mode, 0.5 for two equal ones.

    ``quaternions`` (S, 4) wxyz and ``masses`` (S,) as for :func:`rotation_statistics` (same frame as
    ``estimate`` (4,) wxyz); angles are taken modulo the object's ``symmetry``
    (:func:`rbpose.common.symmetry.symmetric_angle_deg`): turns about a continuous symmetry axis and a discrete
    symmetry's rotations are the same pose, not ambiguity. 0.0 when the masses are all zero.
    """
    mass = np.asarray(masses, dtype=np.float64)
    top = _top_k(mass, top_k)
    wt = mass[top]
    total = float(wt.sum())
    if not total > 0:
        return 0.0
    qt = np.asarray(quaternions, dtype=np.float64)[top]
    e = quaternion_to_matrix(np.asarray(estimate, dtype=np.float64).reshape(4))
    far = symmetric_angle_deg(quaternion_to_matrix(qt), e, symmetry) > separation_deg
    return float(wt[far].sum() / total)


def _top_k(mass: np.ndarray, top_k: int) -> np.ndarray:
    """Indices of the ``top_k`` largest entries of ``mass`` (S,), in no particular order (all of them when
    S <= top_k)."""
    k = int(min(top_k, mass.size))
    return np.argpartition(-mass, k - 1)[:k] if 0 < k < mass.size else np.arange(k)
