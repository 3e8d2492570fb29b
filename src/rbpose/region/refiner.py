"""Region-based pose refinement on correspondence lines (docs/algorithm.md §15.2), after the sparse approach of
SRT3D (Stoiber et al., IJCV 2022), implemented here from its equations.

From a start pose, the stored view nearest to the camera direction gives ``N`` contour points; each is
projected with its normal to a *correspondence line* through the image. Colours sampled along the line are
turned into foreground probabilities by two colour histograms (16³ RGB bins) learned from the image itself
around the start pose, and a smoothed step function gives a discrete distribution of where the contour lies
on the line. Its mean μ and variance σ² (pixels) make one residual per line, ``n·Δuv(θ) − μ``, whose Newton
step over the 6-d pose (rotation about the object's reference point and translation, camera frame, with
Tikhonov regularisation) moves the projected contour onto the image's. Coarse-to-fine: the lines' segment
length shrinks over the iterations (``scales``, pixels). No state but the optional histograms, which a
caller may carry from frame to frame (:attr:`RefineResult.histograms`).

Shapes: image (H, W, 3) uint8 RGB; K (3, 3); poses ``T_cam_body`` (4, 4) metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rbpose.common.geometry import axis_angle_to_matrix
from rbpose.region.viewpoints import ViewpointModel

__all__ = ["RefinerParams", "ColourHistograms", "RefineResult", "RegionRefiner"]

_BINS = 16
_SHIFT = 4  # 256 / 16


@dataclass(frozen=True)
class RefinerParams:
    """Refiner settings. ``scales``: segment length (px) of each iteration; ``segments``: samples per line;
    ``positions``: contour hypotheses per line (odd); ``step_amplitude`` / ``step_slope``: the smoothed step
    (slope in segments); ``reg_rotation`` (px²/rad²) / ``reg_translation`` (px²/m²): Tikhonov terms;
    ``learn_rate``: weight of this frame's histograms against carried ones; ``relearn``: how many iterations after the
    first learn them again at their own pose; ``min_lines``: fewer valid
    lines than this and the start pose is returned unchanged (``converged`` False)."""

    scales: tuple[float, ...] = (6.0, 4.0, 2.0, 1.0, 1.0)
    segments: int = 16
    positions: int = 9
    step_amplitude: float = 0.43
    step_slope: float = 0.5
    reg_rotation: float = 1000.0
    reg_translation: float = 30000.0
    learn_rate: float = 0.2
    min_lines: int = 20
    relearn: int = 4  # iterations after the first that learn the histograms again at their pose
    hist_offsets_px: tuple[float, ...] = (3.0, 6.0, 9.0, 12.0, 15.0, 18.0)

    def __post_init__(self) -> None:
        if not self.scales or min(self.scales) <= 0:
            raise ValueError(f"scales must be positive, got {self.scales}")
        if self.positions % 2 != 1 or self.positions >= self.segments:
            raise ValueError("positions must be odd and fewer than segments")
        if not 0.0 < self.step_amplitude < 0.5:
            raise ValueError("step_amplitude must be in (0, 0.5)")


@dataclass
class ColourHistograms:
    """Normalised foreground / background colour histograms (4096,) float64 each."""

    foreground: np.ndarray
    background: np.ndarray

    def blended(self, other: ColourHistograms, rate: float) -> ColourHistograms:
        """``(1 − rate) · self + rate · other``."""
        return ColourHistograms((1 - rate) * self.foreground + rate * other.foreground,
                                (1 - rate) * self.background + rate * other.background)

    def foreground_probability(self, bins: np.ndarray) -> np.ndarray:
        """p(foreground | colour) of bin indices (any shape)."""
        f, b = self.foreground[bins], self.background[bins]
        return f / np.maximum(f + b, 1e-12)


@dataclass
class RefineResult:
    """``pose`` (4, 4) refined; ``lines`` valid lines at the last iteration; ``contour_fraction`` the share of
    them whose contour was found within 2 px of the projection (agreement of model and image, [0, 1]);
    ``moved_px`` the mean contour shift over the iterations (px); ``converged``; ``histograms``."""

    pose: np.ndarray
    lines: int
    contour_fraction: float
    moved_px: float
    converged: bool
    histograms: ColourHistograms | None


def _bins(pixels: np.ndarray) -> np.ndarray:
    p = pixels.astype(np.int32) >> _SHIFT
    return (p[..., 0] * _BINS + p[..., 1]) * _BINS + p[..., 2]


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3, 3) cross-product matrices of (n, 3) vectors."""
    o = np.zeros((len(v), 3, 3))
    o[:, 0, 1], o[:, 0, 2], o[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    o[:, 1, 0], o[:, 2, 0], o[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return o


class RegionRefiner:
    """Refines poses of one object against images (module docstring)."""

    def __init__(self, model: ViewpointModel, params: RefinerParams | None = None) -> None:
        self.model = model
        self.params = params or RefinerParams()
        p = self.params
        half = p.segments / 2.0
        self._x = np.arange(p.segments) + 0.5 - half  # segment centres, in segments, outward positive
        self._delta = np.arange(p.positions) - (p.positions - 1) / 2.0  # contour hypotheses, in segments
        xs = self._x[None, :] - self._delta[:, None]  # (positions, segments)
        self._hf = (0.5 - p.step_amplitude * np.tanh(xs / (2.0 * p.step_slope))).astype(np.float32)  # p(fg | offset)
        self._hist_offsets = np.asarray(p.hist_offsets_px, dtype=np.float64)

    # -- the pieces ---------------------------------------------------------------------------------------
    def _project(self, T: np.ndarray, K: np.ndarray, shape: tuple[int, int]):
        """Camera-frame contour points (n, 3), their pixels (n, 2), image normals (n, 2) and the body
        distances (n,) fg / bg of the view nearest to pose ``T``, restricted to points in front and inside."""
        m = self.model
        R, t = T[:3, :3], T[:3, 3]
        v = m.view_for(R, t)
        X = m.centres[v].astype(np.float64) @ R.T + t
        n3 = m.normals[v].astype(np.float64) @ R.T
        z = X[:, 2]
        ok = z > 1e-3
        zs = np.where(ok, z, 1)
        uv = np.stack([K[0, 0] * X[:, 0] / zs + K[0, 2], K[1, 1] * X[:, 1] / zs + K[1, 2]], axis=1)
        n2 = n3[:, :2] * np.array([K[0, 0], K[1, 1]])
        nn = np.sqrt((n2 * n2).sum(axis=1))
        ok &= nn > 1e-9
        n2 = n2 / np.maximum(nn, 1e-9)[:, None]
        h, w = shape
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        f_px = 0.5 * (K[0, 0] + K[1, 1]) / zs[ok]
        return X[ok], uv[ok], n2[ok], m.fg_dist[v][ok] * f_px, m.bg_dist[v][ok] * f_px

    @staticmethod
    def _sample(image: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colour-bin indices and in-image mask at pixel positions ``pts`` (..., 2) (nearest pixel)."""
        h, w = image.shape[:2]
        ij = np.rint(pts).astype(np.int64)
        u, v = ij[..., 0], ij[..., 1]
        inside = (u.view(np.uint64) < w) & (v.view(np.uint64) < h)  # a negative index wraps to a huge one
        flat = np.where(inside, v * w + u, 0)
        return _bins(np.take(image.reshape(-1, 3), flat, axis=0)), inside  # take: 2x fancy indexing

    def histograms(self, image: np.ndarray, K: np.ndarray, T: np.ndarray) -> ColourHistograms | None:
        """Colour histograms learned along the lines of pose ``T``: foreground inside the contour (up to
        the silhouette's own extent), background outside (up to the next silhouette part)."""
        return self._histograms(image, self._project(T, K, image.shape[:2]))

    def _histograms(self, image: np.ndarray, proj) -> ColourHistograms | None:
        X, uv, n2, fg_px, bg_px = proj
        if len(X) < self.params.min_lines:
            return None
        off = self._hist_offsets
        step = off[None, :, None] * n2[:, None, :]
        bins, inside = self._sample(image, np.concatenate([uv[:, None, :] - step, uv[:, None, :] + step], axis=1))
        k = len(off)
        fb, fin, bb, bin_ = bins[:, :k], inside[:, :k], bins[:, k:], inside[:, k:]
        fin &= off[None, :] < 0.9 * fg_px[:, None]
        bin_ &= off[None, :] < 0.9 * bg_px[:, None]
        fgh = np.bincount(fb[fin], minlength=_BINS ** 3).astype(np.float64) + 1e-3
        bgh = np.bincount(bb[bin_], minlength=_BINS ** 3).astype(np.float64) + 1e-3
        return ColourHistograms(fgh / fgh.sum(), bgh / bgh.sum())

    def _lines(self, image, proj, hist: ColourHistograms, scale: float):
        """Per valid line (all its samples inside the image; at coarse scales only where the silhouette reaches
        half the line inward): camera point X (n, 3), normal n2 (n, 2), contour mean μ and variance σ² (px)."""
        X, uv, n2, fg_px, _ = proj
        p = self.params
        keep = (fg_px >= 0.25 * p.segments * scale) | (scale <= 1.0)
        X, uv, n2 = X[keep], uv[keep], n2[keep]
        pts = uv[:, None, :] + (self._x * scale)[None, :, None] * n2[:, None, :]
        bins, inside = self._sample(image, pts)
        valid = inside.all(axis=1)
        X, n2, bins = X[valid], n2[valid], bins[valid]
        pf = hist.foreground_probability(bins).astype(np.float32)[:, None, :]  # (n, 1, segments)
        # log p(contour at δ) = Σ_segments log(h_f(x − δ) p_f + (1 − h_f(x − δ)) (1 − p_f)); h_f stays within
        # 0.5 ± step_amplitude, so the argument is never 0
        logp = np.log((1.0 - pf) + self._hf[None] * (2.0 * pf - 1.0)).sum(axis=2, dtype=np.float64)
        logp -= logp.max(axis=1, keepdims=True)
        prob = np.exp(logp)
        prob /= prob.sum(axis=1, keepdims=True)
        d = self._delta * scale
        mu = prob @ d
        var = np.maximum(prob @ (d * d) - mu * mu, (0.5 * scale) ** 2)
        return X, n2, mu, var

    # -- the refinement -----------------------------------------------------------------------------------
    def refine(self, image: np.ndarray, K: np.ndarray, T0: np.ndarray,
               histograms: ColourHistograms | None = None) -> RefineResult:
        """Refine ``T0`` (4, 4) on ``image`` (H, W, 3) uint8 with intrinsics ``K`` (3, 3)."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        T = np.array(T0, dtype=np.float64)
        K = np.asarray(K, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or K.shape != (3, 3):
            raise ValueError("T0 must be a finite (4, 4) pose and K (3, 3)")
        p = self.params
        c_body = self.model.center_m.astype(np.float64)
        moved: list[float] = []
        hist = histograms
        mu = np.zeros(0)
        for i, scale in enumerate(p.scales):
            proj = self._project(T, K, image.shape[:2])
            if i <= p.relearn:  # colour statistics at the pose as it is now (the start's may straddle the edge)
                now = self._histograms(image, proj)
                if now is None and i == 0:
                    return RefineResult(T, 0, 0.0, 0.0, False, histograms)
                if now is not None:
                    hist = now if histograms is None else histograms.blended(now, p.learn_rate)
            X, n2, mu, var = self._lines(image, proj, hist, scale)
            if len(X) < p.min_lines:
                return RefineResult(np.array(T0, dtype=np.float64), len(X), 0.0, 0.0, False, hist)
            J = self._jacobian(X, n2, K, T[:3, :3] @ c_body + T[:3, 3])
            w = 1.0 / var
            H = (J * w[:, None]).T @ J
            b = (J * (w * mu)[:, None]).sum(axis=0)
            H[:3, :3] += np.eye(3) * p.reg_rotation
            H[3:, 3:] += np.eye(3) * p.reg_translation
            T = self._apply(T, np.linalg.solve(H, b), c_body)
            moved.append(float(np.mean(np.abs(mu))))
        # agreement at the last iteration (its lines, before its small final step)
        frac = float(np.mean(np.abs(mu) < 2.0)) if len(mu) else 0.0
        return RefineResult(T, int(len(mu)), frac, float(np.mean(moved)), True, hist)

    @staticmethod
    def _jacobian(X: np.ndarray, n2: np.ndarray, K: np.ndarray, c_cam: np.ndarray) -> np.ndarray:
        """(n, 6) derivative of each line's contour displacement along its normal (px) by the pose update
        (rotation about ``c_cam``, then translation; camera frame)."""
        x, y, z = X[:, 0], X[:, 1], X[:, 2]
        fx, fy = K[0, 0], K[1, 1]
        dpi = np.zeros((len(X), 2, 3))
        dpi[:, 0, 0], dpi[:, 0, 2] = fx / z, -fx * x / (z * z)
        dpi[:, 1, 1], dpi[:, 1, 2] = fy / z, -fy * y / (z * z)
        row = np.einsum("ni,nij->nj", n2, dpi)  # (n, 3): d(displacement)/dX
        j_rot = -np.einsum("nj,njk->nk", row, _skew(X - c_cam))
        return np.concatenate([j_rot, row], axis=1)

    @staticmethod
    def _apply(T: np.ndarray, theta: np.ndarray, c_body: np.ndarray) -> np.ndarray:
        R, t = T[:3, :3], T[:3, 3]
        c_cam = R @ c_body + t
        dR = axis_angle_to_matrix(theta[:3])
        out = np.eye(4)
        out[:3, :3] = dR @ R
        out[:3, 3] = dR @ (t - c_cam) + c_cam + theta[3:]
        return out
