"""A synthetic measurement model and codebook for tests and benches of the filter core (no encoder, no GPU).

:class:`SyntheticSimilarity` plays the scorer's part (docs/CONTRACTS.md "Scoring result") for a known true
pose: the similarity of particle i's RoI to codebook rotation j is a smooth function of

- the rotation error between R_j and the allocentric rotation the particle sees, ``R_ray(t_i)ᵀ R_true``
  (minimised over the object's symmetry rotations, so a symmetric object has several equally similar
  entries),
- the crop-centre error in units of the particle's crop side (:func:`rbpose.common.roi.crop_side_px`, the
  side the crops and the filter use), and
- the crop-scale error ``log(z_i / z_true)`` (depth is observed through crop scale, docs/algorithm.md §5):

    S_ij = b + (a - b) · exp(-θ_ij² / 2σ_R²) · exp(-|Δc_i|² / 2σ_c²) · exp(-log²(z_i / z) / 2σ_s²) + noise,

with ``b`` the similarity of background crops (also what every particle gets when the object is absent) and
independent uniform noise of standard deviation ``noise`` on every entry.
It is a measurement model with the shape of a trained encoder's response, not a stand-in for the bus or
the renderer.

:func:`synthetic_codebook` builds a :class:`rbpose.aae.codebook.RotationCodebook` on the project's near-
uniform grid with k-nearest-neighbour lists; its ``codes`` are placeholder unit rows (the quaternions),
since the synthetic model computes similarities from geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rbpose.aae.codebook import RotationCodebook
from rbpose.aae.so3_grid import make_rotation_grid, nearest_neighbours
from rbpose.common.geometry import (
    egocentric_to_allocentric,
    matrix_to_quaternion,
    normalize_quaternion,
    project_points,
    quaternion_multiply,
)
from rbpose.common.roi import crop_side_px

__all__ = ["SimilarityScores", "SyntheticSimilarity", "scores_from_similarities", "synthetic_codebook"]


def synthetic_codebook(
    spacing_deg: float = 15.0,
    k: int = 12,
    d_render_m: float = 1.0,
    f_ref_px: float = 572.4,
    diameter_m: float = 0.2,
    quaternions: np.ndarray | None = None,
    object_name: str = "synthetic",
) -> RotationCodebook:
    """A codebook on ``make_rotation_grid(spacing_deg)`` (or on ``quaternions`` (M, 4)) with kNN lists.

    The crop side is 1.2 × the object's projected diameter at ``d_render_m``.
    """
    if quaternions is None:
        quaternions = make_rotation_grid(spacing_deg).quaternions
    q = normalize_quaternion(quaternions).astype(np.float32)
    nb, ang = nearest_neighbours(q, k)
    spacing = float(np.median(ang[:, 0]))
    cb = RotationCodebook(
        object_name=object_name,
        quaternions=q,
        codes=q.astype(np.float16),
        neighbours=nb.astype(np.int32),
        d_render_m=float(d_render_m),
        f_ref_px=float(f_ref_px),
        crop_side_px=float(1.2 * diameter_m * f_ref_px / d_render_m),
        input_size=64,
        diameter_m=float(diameter_m),
        symmetry={"type": "none"},
        spacing_deg=spacing,
        encoder_sha256="0" * 64,
    )
    cb.validate("synthetic codebook")
    return cb


@dataclass
class SimilarityScores:
    """A scoring result (docs/CONTRACTS.md): ``support_sims`` (N, S) float16, ``top_idx`` (N, k) int32,
    ``top_sims`` (N, k) float16, ``best`` (N,) float32, ``timings`` ms."""

    support_sims: np.ndarray
    top_idx: np.ndarray
    top_sims: np.ndarray
    best: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class SyntheticSimilarity:
    """Similarities of particle RoIs to codebook rotations for a known true pose (see module docstring).

    ``symmetries`` (G, 4) wxyz object-frame rotations that leave the object's appearance unchanged
    (identity included); ``centre_sigma`` is in units of the crop side, ``scale_sigma`` in log-depth.
    """

    codebook: RotationCodebook
    K: np.ndarray
    peak: float = 0.95
    background: float = 0.25
    rotation_sigma_deg: float = 20.0
    centre_sigma: float = 0.15
    scale_sigma: float = 0.1
    noise: float = 0.005
    symmetries: np.ndarray = field(default_factory=lambda: np.array([[1.0, 0.0, 0.0, 0.0]]))

    def similarities(
        self, translations: np.ndarray, T_cam_obj: np.ndarray | None, rng: np.random.Generator
    ) -> np.ndarray:
        """Full similarities (N, M) float32 of particle translations (N, 3) m; ``T_cam_obj`` None = absent."""
        t = np.asarray(translations, dtype=np.float64)
        n, m = t.shape[0], self.codebook.quaternions.shape[0]
        # uniform noise of standard deviation ``noise`` (cheaper to draw than Gaussian for N × M entries)
        sims = rng.random((n, m), dtype=np.float32)
        sims -= np.float32(0.5)
        sims *= np.float32(self.noise * np.sqrt(12.0))
        sims += np.float32(self.background)
        if T_cam_obj is not None:
            T = np.asarray(T_cam_obj, dtype=np.float64)
            R_allo = egocentric_to_allocentric(np.broadcast_to(T[:3, :3], (n, 3, 3)), t)
            q_seen = matrix_to_quaternion(R_allo)  # (N, 4)
            q_sym = quaternion_multiply(q_seen[:, None, :], self.symmetries[None, :, :])  # (N, G, 4)
            dots = np.abs(q_sym.reshape(-1, 4).astype(np.float32) @ self.codebook.quaternions.T)
            dots = dots.reshape(n, -1, m).max(axis=1)
            theta = np.arccos(np.clip(dots, 0.0, 1.0, out=dots), out=dots)  # half the rotation angle
            side = crop_side_px(t[:, 2], self.K, self.codebook)
            offset = project_points(t, self.K) - project_points(T[:3, 3], self.K)
            centre_err = np.linalg.norm(offset, axis=1) / side
            scale_err = np.log(t[:, 2] / T[2, 3])
            z2 = (centre_err / self.centre_sigma) ** 2 + (scale_err / self.scale_sigma) ** 2
            gain = ((self.peak - self.background) * np.exp(-0.5 * z2)).astype(np.float32)
            # exp(-θ² / 2σ_R²) with θ = 2 · theta
            theta *= theta
            theta *= np.float32(-2.0 / np.radians(self.rotation_sigma_deg) ** 2)
            rot = np.exp(theta, out=theta)
            rot *= gain[:, None]
            sims += rot
        return np.clip(sims, -1.0, 1.0, out=sims)

    def score(
        self,
        translations: np.ndarray,
        support: np.ndarray | None,
        T_cam_obj: np.ndarray | None,
        rng: np.random.Generator,
        top_k: int = 8,
    ) -> SimilarityScores:
        """A scoring result for particles ``translations`` (N, 3) on ``support`` (S,) (None = all M)."""
        return scores_from_similarities(self.similarities(translations, T_cam_obj, rng), support, top_k)


def scores_from_similarities(full: np.ndarray, support: np.ndarray | None, top_k: int = 8) -> SimilarityScores:
    """The scoring result for a full (N, M) similarity matrix: its columns ``support`` (None = all), the
    per-row top-``top_k`` entries and best (e.g. the element-wise max of two objects' similarities: a scene
    with a lookalike)."""
    n, m = full.shape
    k = min(top_k, m)
    if k > 0:
        part = np.argpartition(-full, k - 1, axis=1)[:, :k]
        order = np.argsort(-np.take_along_axis(full, part, 1), axis=1)
        top_idx = np.take_along_axis(part, order, 1).astype(np.int32)
    else:
        top_idx = np.zeros((n, 0), dtype=np.int32)
    top_sims = np.take_along_axis(full, top_idx, 1).astype(np.float16)
    sub = full if support is None else full[:, np.asarray(support)]
    best = full.max(axis=1).astype(np.float32)
    return SimilarityScores(sub.astype(np.float16), top_idx, top_sims, best)
