"""Pose-error metrics: the one metrics module of rbpose.

Every function is pure numpy/scipy (no I/O). Conventions are those of :mod:`rbpose.common.geometry`:
model points ``(P, 3)`` in metres in the object frame, rotations ``R`` ``(3, 3)`` row-major acting on column
vectors, translations ``t`` ``(3,)`` in metres, ``x_cam = R @ x_obj + t``; camera matrix ``K`` ``(3, 3)``
(OpenCV).

Per-frame errors (re-implemented from their definitions; cf. Hinterstoisser et al. 2012 and the BOP
challenge, thodan/bop_toolkit ``pose_error.py``):

- :func:`add_error`  ADD: mean distance between corresponding model points under the two poses (m).
- :func:`adds_error` ADD-S: for each ground-truth-posed point, the distance to the closest
  estimate-posed point, averaged (m). Used for symmetric objects; :func:`add_or_adds_error` picks one.
- :func:`mssd_error` MSSD: max surface distance, minimised over the object's symmetry transformations (m).
- :func:`mspd_error` MSPD: max projected distance, minimised over the symmetry transformations (px).
- :func:`rotation_error_deg` geodesic angle between rotations (deg); :func:`translation_error_m` (m).
- :func:`translation_nees` / :func:`rotation_nees` (both: :func:`pose_nees`) the squared Mahalanobis distance
  of the translation / rotation error under the estimate's own covariance: is the reported uncertainty the
  error's (3 degrees of freedom: median 2.37, 95 % below 7.81)?

Aggregates over frames:

- :func:`auc_ycb` the YCB-Video AUC (PoseCNN's ``VOCap`` convention, see its docstring for the exact
  formula), in [0, 100]; :func:`auc_by_object` per object, pooled over all frames, and the mean over objects.
- :func:`accuracy_below` percentage of errors under a threshold (e.g. ADD < 0.1 · diameter).
- :func:`accuracy_curve` the accuracy–threshold curve that the AUC integrates.

A missing estimate (the tracker produced no pose) is scored as an error of ``inf``: it counts in the number
of frames and is never accurate. ``NaN`` is always refused.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from rbpose.common.geometry import axis_angle_to_matrix, project_points
from rbpose.proto.camera import Intrinsics

__all__ = [
    "MetricInputError",
    "PoseErrors",
    "transform_points",
    "add_error",
    "adds_error",
    "add_or_adds_error",
    "rotation_error_deg",
    "translation_error_m",
    "symmetry_transformations",
    "mssd_error",
    "mspd_error",
    "model_diameter",
    "pose_errors",
    "accuracy_below",
    "accuracy_curve",
    "auc_ycb",
    "auc_by_object",
    "YCB_AUC_MAX_THRESHOLD_M",
]

YCB_AUC_MAX_THRESHOLD_M = 0.1
"""Upper end of the YCB-Video accuracy–threshold curve (0.1 m = 10 cm)."""

_ROTATION_TOL = 1e-3  # |R Rᵀ − I| and |det R − 1| tolerance: float32 estimates must pass.


class MetricInputError(ValueError):
    """A metric got an array of the wrong shape, a non-finite value or a non-rotation."""


# ----------------------------------------------------------------------------------------------- checks


def _points(points: np.ndarray, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise MetricInputError(f"{name} must have shape (P, 3) with P >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise MetricInputError(f"{name} contains NaN or inf")
    return p


def _rotation(R: np.ndarray, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise MetricInputError(f"{name} must have shape (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise MetricInputError(f"{name} contains NaN or inf")
    if np.max(np.abs(R @ R.T - np.eye(3))) > _ROTATION_TOL or abs(np.linalg.det(R) - 1.0) > _ROTATION_TOL:
        raise MetricInputError(f"{name} is not a rotation matrix (R Rᵀ ≠ I or det R ≠ 1)")
    return R


def _translation(t: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape == (3, 1):
        t = t[:, 0]
    if t.shape != (3,):
        raise MetricInputError(f"{name} must have shape (3,) (metres), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise MetricInputError(f"{name} contains NaN or inf")
    return t


def _errors(errors: np.ndarray | Sequence[float], name: str = "errors") -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 1:
        raise MetricInputError(f"{name} must have shape (N,), got {e.shape}")
    if np.any(np.isnan(e)):
        raise MetricInputError(f"{name} contains NaN (score a missing estimate as inf)")
    if np.any(e < 0):
        raise MetricInputError(f"{name} contains negative values")
    return e


# ------------------------------------------------------------------------------------------ per frame


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``R @ p + t`` for each row of ``points`` (P, 3) metres; returns (P, 3) metres."""
    p = _points(points)
    return p @ _rotation(R, "R").T + _translation(t, "t")


def add_error(
    points: np.ndarray, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray
) -> float:
    """ADD (m): ``mean_i |(R_est p_i + t_est) − (R_gt p_i + t_gt)|`` over model points (P, 3) metres."""
    est = transform_points(points, R_est, t_est)
    gt = transform_points(points, R_gt, t_gt)
    return float(np.mean(np.linalg.norm(est - gt, axis=1)))


def adds_error(
    points: np.ndarray, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray
) -> float:
    """ADD-S (m): ``mean_i min_j |(R_gt p_i + t_gt) − (R_est p_j + t_est)|`` (closest-point distance).

    For every ground-truth-posed model point the nearest estimate-posed model point is found with a k-d tree
    (the same direction as the BOP toolkit and PoseCNN). ``points`` (P, 3) metres.
    """
    est = transform_points(points, R_est, t_est)
    gt = transform_points(points, R_gt, t_gt)
    dists, _ = cKDTree(est).query(gt, k=1)
    return float(np.mean(dists))


def add_or_adds_error(
    points: np.ndarray,
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    symmetric: bool,
) -> float:
    """ADD(-S) (m): :func:`adds_error` if the caller marks the object ``symmetric``, else :func:`add_error`.
    """
    fn = adds_error if symmetric else add_error
    return fn(points, R_est, t_est, R_gt, t_gt)


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic rotation error in degrees, ``arccos((tr(R_estᵀ R_gt) − 1) / 2)``, in [0, 180]."""
    Ra = _rotation(R_est, "R_est")
    Rb = _rotation(R_gt, "R_gt")
    cos = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error_m(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Euclidean translation error ``|t_est − t_gt|`` in metres (both (3,) metres)."""
    return float(np.linalg.norm(_translation(t_est, "t_est") - _translation(t_gt, "t_gt")))


CHI2_3_MEDIAN = 2.366  # median of the χ² distribution with 3 degrees of freedom
CHI2_3_95 = 7.815  # its 95th percentile


def translation_nees(t_est: np.ndarray, t_gt: np.ndarray, covariance: np.ndarray) -> float:
    """``eᵀ Σ⁻¹ e`` of the translation error e = t_est − t_gt (3,) m under the estimate's translation covariance
    Σ (3, 3) m² (the top-left block of a published 6×6). NaN when Σ is not a finite positive-definite matrix (no
    covariance to judge). A covariance that describes the error gives χ²₃ values (:data:`CHI2_3_MEDIAN`,
    :data:`CHI2_3_95`); much smaller values mean it is too wide, larger too narrow."""
    return _mahalanobis_sq(_translation(t_est, "t_est") - _translation(t_gt, "t_gt"), covariance)


def rotation_nees(R_est: np.ndarray, R_gt: np.ndarray, covariance: np.ndarray) -> float:
    """``eᵀ Σ⁻¹ e`` of the rotation error e (3,) rad, the rotation vector of R_est R_gtᵀ (a left perturbation about
    the camera axes, the convention of the published covariance), under Σ (3, 3) rad² (the bottom-right block of a
    published 6×6). NaN when Σ is not a finite positive-definite matrix. Meaningless for a symmetric object (its
    error has no single vector): callers skip those."""
    from scipy.spatial.transform import Rotation

    e = Rotation.from_matrix(_rotation(R_est, "R_est") @ _rotation(R_gt, "R_gt").T).as_rotvec()
    return _mahalanobis_sq(e, covariance)


def pose_nees(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
              covariance: np.ndarray | None, symmetric: bool) -> tuple[float, float]:
    """(:func:`translation_nees`, :func:`rotation_nees`) of a pose under its published ``covariance`` (6, 6) over
    (x, y, z, rx, ry, rz): both NaN without one, the rotation's NaN for a ``symmetric`` object."""
    if covariance is None:
        return math.nan, math.nan
    S = np.asarray(covariance, dtype=np.float64)
    return (translation_nees(t_est, t_gt, S[:3, :3]),
            math.nan if symmetric else rotation_nees(R_est, R_gt, S[3:, 3:]))


def _mahalanobis_sq(e: np.ndarray, covariance: np.ndarray) -> float:
    S = np.asarray(covariance, dtype=np.float64)
    if S.shape != (3, 3) or not np.all(np.isfinite(S)):
        return math.nan
    try:
        L = np.linalg.cholesky(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        return math.nan
    y = np.linalg.solve(L, e)
    return float(y @ y)


def symmetry_transformations(
    discrete: Sequence[np.ndarray] = (),
    continuous: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    continuous_steps: int = 360,
) -> np.ndarray:
    """Symmetry transformations ``S`` (S, 4, 4) of an object, in the object frame (metres).

    ``S`` maps the object onto itself: the object posed at ``T`` looks identical posed at ``T @ S``.
    ``discrete``: (4, 4) transformations (identity need not be listed). ``continuous``: at most one
    ``(axis (3,), offset (3,) m)`` pair, a rotation symmetry about ``axis`` through the point ``offset``; it
    is discretised into ``continuous_steps`` rotations by ``2π k / continuous_steps`` (default 1° steps: every
    true symmetric pose is within 0.5° of a sample, moving a point at radius r by at most
    ``2 r sin(0.25°) ≈ 0.0087 r``).
    The result is every product ``C_k @ D_j`` of a continuous step and a discrete one (identity included
    in both), first row the identity.
    """
    ds = [np.eye(4)]
    for i, D in enumerate(discrete):
        D = np.asarray(D, dtype=np.float64)
        if D.shape != (4, 4) or not np.all(np.isfinite(D)):
            raise MetricInputError(f"discrete symmetry {i} must be a finite (4, 4) matrix, got {D.shape}")
        _rotation(D[:3, :3], f"discrete symmetry {i} rotation")
        ds.append(D)
    if len(continuous) > 1:
        raise MetricInputError("at most one continuous symmetry axis is supported")
    cs = [np.eye(4)]
    if continuous:
        if continuous_steps < 1:
            raise MetricInputError(f"continuous_steps must be >= 1, got {continuous_steps}")
        axis = _translation(continuous[0][0], "continuous symmetry axis")
        offset = _translation(continuous[0][1], "continuous symmetry offset")
        norm = np.linalg.norm(axis)
        if norm < 1e-12:
            raise MetricInputError("continuous symmetry axis must be non-zero")
        axis = axis / norm
        cs = []
        for k in range(continuous_steps):
            Rk = axis_angle_to_matrix(axis * (2.0 * np.pi * k / continuous_steps))
            C = np.eye(4)
            C[:3, :3] = Rk
            C[:3, 3] = offset - Rk @ offset  # rotate about the line through `offset`
            cs.append(C)
    return np.stack([C @ D for C in cs for D in ds])


def _symmetries(symmetries: np.ndarray | None) -> np.ndarray:
    if symmetries is None:
        return np.eye(4)[None]
    S = np.asarray(symmetries, dtype=np.float64)
    if S.ndim != 3 or S.shape[1:] != (4, 4) or S.shape[0] == 0:
        raise MetricInputError(f"symmetries must have shape (S, 4, 4) with S >= 1, got {S.shape}")
    if not np.all(np.isfinite(S)):
        raise MetricInputError("symmetries contain NaN or inf")
    return S


def _gt_symmetric_poses(R_gt: np.ndarray, t_gt: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth poses ``T_gt @ S_k``: rotations (S, 3, 3), translations (S, 3)."""
    Rs = R_gt @ S[:, :3, :3]
    ts = (S[:, :3, 3] @ R_gt.T) + t_gt
    return Rs, ts


def _posed_blocks(
    points: np.ndarray, Rs: np.ndarray, ts: np.ndarray, max_points: int = 1 << 20
) -> Iterator[np.ndarray]:
    """Yield ``points`` posed by blocks of the poses ``(Rs (S, 3, 3), ts (S, 3))``: arrays (B, P, 3), at most
    ``max_points`` points per block (bounds memory for many symmetries × many vertices)."""
    block = max(1, max_points // len(points))
    for start in range(0, len(Rs), block):
        R, t = Rs[start : start + block], ts[start : start + block]
        yield np.einsum("sij,pj->spi", R, points) + t[:, None, :]


def mssd_error(
    points: np.ndarray,
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    symmetries: np.ndarray | None = None,
) -> float:
    """MSSD (m): ``min_k max_i |T_est p_i − T_gt S_k p_i|``.

    ``points`` (P, 3) metres (BOP uses the mesh vertices); ``symmetries`` (S, 4, 4) from
    :func:`symmetry_transformations` (None: no symmetry).
    """
    p = _points(points)
    S = _symmetries(symmetries)
    R_gt = _rotation(R_gt, "R_gt")
    t_gt = _translation(t_gt, "t_gt")
    est = transform_points(p, R_est, t_est)
    Rs, ts = _gt_symmetric_poses(R_gt, t_gt, S)
    best = np.inf
    for gts in _posed_blocks(p, Rs, ts):
        best = min(best, float(np.min(np.max(np.linalg.norm(gts - est[None], axis=2), axis=1))))
    return best


def mspd_error(
    points: np.ndarray,
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray,
    symmetries: np.ndarray | None = None,
) -> float:
    """MSPD (px): ``min_k max_i |π(T_est p_i) − π(T_gt S_k p_i)|`` with ``π`` the projection through ``K``.

    ``points`` (P, 3) metres, ``K`` (3, 3). The ground-truth-posed points must lie in front of the camera
    (z > 0); an estimate with a point at z <= 0 gets ``inf``.
    """
    p = _points(points)
    S = _symmetries(symmetries)
    try:
        K = Intrinsics.from_K(K).K  # the one validation of a camera matrix (rbpose.proto.camera)
    except ValueError as exc:
        raise MetricInputError(str(exc)) from None
    R_gt = _rotation(R_gt, "R_gt")
    t_gt = _translation(t_gt, "t_gt")
    est = transform_points(p, R_est, t_est)
    Rs, ts = _gt_symmetric_poses(R_gt, t_gt, S)
    est_behind = bool(np.any(est[:, 2] <= 0))
    uv_est = None if est_behind else project_points(est, K)
    best = np.inf
    for gts in _posed_blocks(p, Rs, ts):
        if np.any(gts[..., 2] <= 0):
            raise MetricInputError("ground-truth-posed model points must be in front of the camera (z > 0)")
        if uv_est is not None:
            d = np.linalg.norm(project_points(gts, K) - uv_est[None], axis=2)
            best = min(best, float(np.min(np.max(d, axis=1))))
    return float("inf") if est_behind else best


def model_diameter(points: np.ndarray) -> float:
    """Largest distance (m) between two model points (P, 3) metres (exact, over the convex hull)."""
    p = _points(points)
    if len(p) > 4:
        from scipy.spatial import ConvexHull, QhullError

        try:
            p = p[ConvexHull(p).vertices]
        except QhullError:  # degenerate (flat) point set: use all points
            pass
    d = 0.0
    for start in range(0, len(p), 1024):  # chunked to bound memory at O(1024 · P)
        block = p[start : start + 1024]
        d = max(d, float(np.max(np.linalg.norm(block[:, None] - p[None], axis=2))))
    return d


@dataclass(frozen=True)
class PoseErrors:
    """All per-frame errors of one estimate. Metres, degrees, pixels; ``None`` where not computed."""

    add_m: float
    adds_m: float
    rotation_error_deg: float
    translation_error_m: float
    mssd_m: float | None = None
    mspd_px: float | None = None


def pose_errors(
    points: np.ndarray,
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray | None = None,
    symmetries: np.ndarray | None = None,
    bop: bool = False,
) -> PoseErrors:
    """ADD, ADD-S, rotation and translation errors of one estimate; MSSD (and MSPD if ``K``) when ``bop``."""
    mssd = mspd = None
    if bop:
        mssd = mssd_error(points, R_est, t_est, R_gt, t_gt, symmetries)
        if K is not None:
            mspd = mspd_error(points, R_est, t_est, R_gt, t_gt, K, symmetries)
    return PoseErrors(
        add_m=add_error(points, R_est, t_est, R_gt, t_gt),
        adds_m=adds_error(points, R_est, t_est, R_gt, t_gt),
        rotation_error_deg=rotation_error_deg(R_est, R_gt),
        translation_error_m=translation_error_m(t_est, t_gt),
        mssd_m=mssd,
        mspd_px=mspd,
    )


# -------------------------------------------------------------------------------------- over frames


def accuracy_below(errors: np.ndarray | Sequence[float], thresholds: float | np.ndarray) -> float:
    """Percentage (0–100) of ``errors`` (N,) strictly below ``thresholds`` (scalar or (N,), same unit).

    E.g. ADD < 0.1 · diameter: ``accuracy_below(add, 0.1 * diameter)``. Empty input gives NaN.
    """
    e = _errors(errors)
    th = np.asarray(thresholds, dtype=np.float64)
    if th.ndim not in (0, 1) or (th.ndim == 1 and th.shape != e.shape):
        raise MetricInputError(f"thresholds must be a scalar or have shape {e.shape}, got {th.shape}")
    if len(e) == 0:
        return float("nan")
    return float(100.0 * np.mean(e < th))


def accuracy_curve(errors: np.ndarray | Sequence[float], thresholds: np.ndarray) -> np.ndarray:
    """Fraction (0–1) of ``errors`` (N,) that are ``<= threshold`` for each of ``thresholds`` (T,)."""
    e = np.sort(_errors(errors))
    th = np.asarray(thresholds, dtype=np.float64)
    if th.ndim != 1:
        raise MetricInputError(f"thresholds must have shape (T,), got {th.shape}")
    if len(e) == 0:
        return np.full(th.shape, np.nan)
    return np.searchsorted(e, th, side="right") / len(e)


def auc_ycb(errors: np.ndarray | Sequence[float], max_threshold: float = YCB_AUC_MAX_THRESHOLD_M) -> float:
    """YCB-Video AUC (0–100) of the accuracy–threshold curve over thresholds [0, ``max_threshold``] (m).

    Convention (PoseCNN's ``VOCap``, re-derived): sort the N errors, drop those > ``max_threshold`` (they
    still count in N), let ``e_0 <= … <= e_{m−1}`` be the rest and ``a_k = (k + 1) / N`` the accuracy at
    ``e_k``. The curve is the step function through ``(0, 0), (e_0, a_0), …, (e_{m−1}, a_{m−1}),
    (max_threshold, a_{m−1})``, made non-decreasing, and integrated with the value at the right end of
    each step (intervals of zero length, i.e. tied errors, contribute nothing); the area is divided by
    ``max_threshold`` and multiplied by 100.

    Closed form: ``AUC = 100 / (N · max_threshold) · (Σ_{e_i <= max} (max_threshold − e_i) + e_{m−1})``.
    The first term is the exact area under the empirical accuracy curve ``#{e_i <= x} / N``; VOCap's
    right-end rule adds ``e_{m−1} / N`` (at most ``100 / N`` AUC points). So constant errors ``e`` give
    ``100 · ((0.1 − e) / 0.1 + e / (0.1 N))``, errors all > ``max_threshold`` give 0, all zero give 100.
    ``inf`` errors (missing estimates) count as failures. Empty input gives NaN.
    """
    e = _errors(errors)
    if not (np.isfinite(max_threshold) and max_threshold > 0):
        raise MetricInputError(f"max_threshold must be finite and > 0, got {max_threshold}")
    n = len(e)
    if n == 0:
        return float("nan")
    kept = np.sort(e[e <= max_threshold])
    if len(kept) == 0:
        return 0.0
    accuracy = np.arange(1, len(kept) + 1) / n
    x = np.concatenate([[0.0], kept, [max_threshold]])
    y = np.concatenate([[0.0], accuracy, [accuracy[-1]]])
    y = np.maximum.accumulate(y)
    step = np.flatnonzero(x[1:] != x[:-1]) + 1  # right end of each step of non-zero width
    area = float(np.sum((x[step] - x[step - 1]) * y[step]))
    return 100.0 * area / max_threshold


def auc_by_object(
    errors_by_object: Mapping[str, np.ndarray | Sequence[float]],
    max_threshold: float = YCB_AUC_MAX_THRESHOLD_M,
) -> dict[str, float]:
    """:func:`auc_ycb` per object, plus ``"all"`` (frames of every object pooled, the YCB-Video "ALL") and
    ``"mean_over_objects"`` (the unweighted mean of the per-object AUCs). Object names must not be
    ``"all"`` or ``"mean_over_objects"``.
    """
    out: dict[str, float] = {}
    for name, errs in errors_by_object.items():
        if name in ("all", "mean_over_objects"):
            raise MetricInputError(f"object name {name!r} is reserved")
        out[name] = auc_ycb(_errors(errs, f"errors of {name!r}"), max_threshold)
    pooled = [np.asarray(v, dtype=np.float64).ravel() for v in errors_by_object.values()]
    out["all"] = auc_ycb(np.concatenate(pooled) if pooled else np.zeros(0), max_threshold)
    per_object = [v for k, v in out.items() if k != "all"]
    out["mean_over_objects"] = float(np.mean(per_object)) if per_object else float("nan")
    return out
