"""A near-uniform rotation grid on SO(3) for codebooks (numpy only, no torch).

The grid is a product of viewing directions and in-plane angles:

- viewing directions ``d_v`` (object frame, unit, pointing from the object to the camera) on a Fibonacci
  sphere, ``n_views ≈ 4π / θ²`` for a spacing θ (rad);
- in-plane angles ``γ_k = k · 2π / n_inplane``, ``n_inplane = round(360° / θ°)``, rotations about the optical
  axis.

Rotation (allocentric, object → camera) of entry ``j = v · n_inplane + k``: ``R_j = Rz(γ_k) @ R_view(d_v)``,
where ``R_view(d)`` turns ``d`` onto the camera's −z axis (the camera looks at the object from ``d``) with the
object's +z axis pointing up in the image where possible. Because ``Rz`` rotates about the optical axis
through the camera centre, the view of ``R_j`` for an object on the optical axis is exactly the view of
``R_view(d_v)`` rotated in the image plane about the principal point: each viewpoint is rendered once.

Haar measure factorises into the sphere of directions times the uniform circle of in-plane angles, so the
grid is near-uniform on SO(3) (unlike an Euler grid, which oversamples the poles).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rbpose.common.geometry import matrix_to_quaternion

__all__ = [
    "RotationGrid",
    "fibonacci_sphere",
    "view_rotation",
    "inplane_rotation",
    "make_rotation_grid",
    "nearest_neighbours",
    "grid_statistics",
]


@dataclass(frozen=True)
class RotationGrid:
    """Rotation grid: ``quaternions`` (M, 4) wxyz, M = n_views · n_inplane, view-major order.

    ``view_dirs`` (n_views, 3) object-frame viewing directions, ``view_rotations`` (n_views, 3, 3)
    ``R_view``, ``inplane_deg`` (n_inplane,) angles γ in degrees, ``spacing_deg`` the requested spacing.
    """

    quaternions: np.ndarray
    view_dirs: np.ndarray
    view_rotations: np.ndarray
    inplane_deg: np.ndarray
    spacing_deg: float

    @property
    def n_views(self) -> int:
        return int(self.view_dirs.shape[0])

    @property
    def n_inplane(self) -> int:
        return int(self.inplane_deg.shape[0])

    @property
    def size(self) -> int:
        return int(self.quaternions.shape[0])


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors (n, 3) on the sphere (Fibonacci / golden-angle spiral)."""
    if n < 1:
        raise ValueError(f"need at least one point, got n={n}")
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def view_rotation(d: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) (object → camera) seeing the object from object-frame directions ``d`` (..., 3).

    ``R @ d = (0, 0, -1)``: the camera sits along ``d``. The object's +z axis points up in the image (−y)
    unless ``d`` is within ~8° of ±z, where the object's +x axis is used instead.
    """
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    z_c = -d
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), d.shape).copy()
    near_pole = np.abs(d[..., 2]) > 0.99
    up[near_pole] = np.array([1.0, 0.0, 0.0])
    y_c = -(up - np.sum(up * z_c, axis=-1, keepdims=True) * z_c)
    y_c /= np.linalg.norm(y_c, axis=-1, keepdims=True)
    x_c = np.cross(y_c, z_c)
    return np.stack([x_c, y_c, z_c], axis=-2)


def inplane_rotation(gamma_deg: np.ndarray | float) -> np.ndarray:
    """Rotations (..., 3, 3) by ``gamma_deg`` about the camera's optical (z) axis."""
    g = np.radians(np.asarray(gamma_deg, dtype=np.float64))
    c, s = np.cos(g), np.sin(g)
    R = np.zeros(g.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def make_rotation_grid(spacing_deg: float = 10.0) -> RotationGrid:
    """Near-uniform grid with about ``spacing_deg`` between neighbouring rotations.

    ``n_views = round(4π / θ²)``, ``n_inplane = round(360 / spacing_deg)``; e.g. 10° → 413 × 36 = 14,868.
    """
    if not (0.5 <= spacing_deg <= 90.0):
        raise ValueError(f"spacing_deg must be in [0.5, 90], got {spacing_deg}")
    theta = math.radians(spacing_deg)
    n_views = max(2, round(4.0 * math.pi / theta**2))
    n_inplane = max(1, round(360.0 / spacing_deg))
    dirs = fibonacci_sphere(n_views)
    r_view = view_rotation(dirs)
    gammas = np.arange(n_inplane) * (360.0 / n_inplane)
    r_ip = inplane_rotation(gammas)
    R = np.einsum("kab,vbc->vkac", r_ip, r_view).reshape(-1, 3, 3)
    q = matrix_to_quaternion(R).astype(np.float32)
    return RotationGrid(q, dirs, r_view, gammas, float(spacing_deg))


def nearest_neighbours(quaternions: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest other rotations of each rotation (geodesic, ``q ≡ -q``).

    Returns (indices (M, k) int32 sorted by distance, angles (M, k) float32 degrees).
    """
    from scipy.spatial import cKDTree

    q = np.asarray(quaternions, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    m = q.shape[0]
    if not (1 <= k < m):
        raise ValueError(f"k must be in [1, M-1={m - 1}], got {k}")
    tree = cKDTree(np.concatenate([q, -q]))
    # Chordal distance to the closer of ±q_j is monotonic in the geodesic angle; query extra neighbours so
    # that duplicates (both signs of a far rotation) and the point itself can be dropped.
    n_query = min(2 * m, 2 * k + 2)
    _, idx = tree.query(q, k=n_query)
    idx = idx % m
    out = np.empty((m, k), dtype=np.int32)
    for i in range(m):
        row = idx[i]
        _, first = np.unique(row, return_index=True)
        uniq = row[np.sort(first)]
        uniq = uniq[uniq != i]
        if uniq.shape[0] < k:
            raise ValueError("neighbour query returned too few distinct rotations")
        out[i] = uniq[:k]
    dots = np.abs(np.einsum("md,mkd->mk", q, q[out]))
    ang = np.degrees(2.0 * np.arccos(np.clip(dots, 0.0, 1.0))).astype(np.float32)
    order = np.argsort(ang, axis=1, kind="stable")
    return np.take_along_axis(out, order, 1), np.take_along_axis(ang, order, 1)


def grid_statistics(quaternions: np.ndarray, n_probe: int = 20000, seed: int = 0) -> dict:
    """Spacing figures of a rotation set (degrees).

    ``nn_max`` / ``nn_mean``: largest / mean angle from a grid rotation to its nearest other grid rotation;
    ``cover_median`` / ``cover_p99`` / ``cover_max``: distance from ``n_probe`` uniformly random rotations to
    the nearest grid rotation (the retrieval error of a perfect encoder).
    """
    from scipy.spatial import cKDTree

    q = np.asarray(quaternions, dtype=np.float64)
    _, ang = nearest_neighbours(q, 1)
    rng = np.random.default_rng(seed)
    probe = rng.normal(size=(n_probe, 4))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    tree = cKDTree(np.concatenate([q, -q]))
    dist, _ = tree.query(probe, k=1)
    cover = np.degrees(4.0 * np.arcsin(np.clip(dist / 2.0, 0.0, 1.0)))
    return {
        "size": int(q.shape[0]),
        "nn_max_deg": float(ang.max()),
        "nn_mean_deg": float(ang.mean()),
        "cover_median_deg": float(np.median(cover)),
        "cover_p99_deg": float(np.percentile(cover, 99)),
        "cover_max_deg": float(cover.max()),
    }

