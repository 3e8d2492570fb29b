"""Rotation and camera geometry: the one set of conventions used everywhere in rbpose.

Conventions (stated once, used by every module and every message):

- Quaternions are unit quaternions in **wxyz** order (scalar first), shape ``(..., 4)``, float.
  ``q`` and ``-q`` are the same rotation; functions returning quaternions return ``w >= 0``.
- Rotation matrices are row-major ``(..., 3, 3)`` and act on column vectors: ``x_cam = R @ x_obj + t``.
- A pose ``T_cam_obj`` is a ``(4, 4)`` matrix mapping object-frame points (metres) to the camera frame.
- Camera frame is OpenCV's: x right, y down, z forward. Pixel ``(u, v)`` with ``u`` along x, ``v`` along y;
  ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``; pixel centres at integer coordinates.
- Translations in metres.
- The codebook stores **allocentric** rotations: the rotation an object has when seen on the optical axis.
  An object at translation ``t`` off the axis looks like the same object rotated by the ray rotation
  ``R_ray(t)`` (the rotation turning the optical axis onto ``t``); the egocentric (camera-frame) rotation is
  ``R_ego = R_ray(t) @ R_allo``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "quaternion_multiply",
    "quaternion_conjugate",
    "normalize_quaternion",
    "quaternion_angle_deg",
    "rotation_angle_deg",
    "markley_mean",
    "axis_angle_to_matrix",
    "ray_rotation",
    "allocentric_to_egocentric",
    "egocentric_to_allocentric",
    "project_points",
    "uvz_to_translation",
    "translation_to_uvz",
    "pose_matrix",
    "random_rotations",
]


def normalize_quaternion(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (..., 4) wxyz with ``w >= 0``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) wxyz (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) wxyz, ``w >= 0``, from rotation matrices (..., 3, 3) (numerically robust)."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Shepperd's method: pick the largest of (w, x, y, z) to divide by.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    for i in range(m.shape[0]):
        a = m[i]
        if k[i] == 0:
            s = np.sqrt(max(tr[i] + 1.0, 1e-12)) * 2
            out[i] = [0.25 * s, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s]
        elif k[i] == 1:
            s = np.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 1e-12)) * 2
            out[i] = [(a[2, 1] - a[1, 2]) / s, 0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s]
        elif k[i] == 2:
            s = np.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 1e-12)) * 2
            out[i] = [(a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s]
        else:
            s = np.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 1e-12)) * 2
            out[i] = [(a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s]
    return normalize_quaternion(out).reshape(R.shape[:-2] + (4,))


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` (..., 4) wxyz: the rotation ``R(a) @ R(b)``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quaternion_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse rotation of unit quaternion(s) (..., 4) wxyz."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quaternion_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle in degrees between rotations given as quaternions (..., 4) wxyz."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    d = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(d))


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angle in degrees between rotation matrices (..., 3, 3)."""
    Ra = np.asarray(Ra, dtype=np.float64)
    Rb = np.asarray(Rb, dtype=np.float64)
    tr = np.einsum("...ij,...ij->...", Ra, Rb)  # trace(Ra^T Rb)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def markley_mean(q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted quaternion mean (Markley et al. 2007): the top eigenvector of ``Σ w q qᵀ``.

    ``q`` (K, 4) wxyz, ``weights`` (K,) non-negative (uniform if None). Sign-invariant. Returns (4,) wxyz.
    """
    q = np.asarray(q, dtype=np.float64)
    w = np.ones(len(q)) if weights is None else np.asarray(weights, dtype=np.float64)
    M = (q * w[:, None]).T @ q
    vals, vecs = np.linalg.eigh(M)
    return normalize_quaternion(vecs[:, -1])


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3) in radians (Rodrigues)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    k = v / np.maximum(theta, 1e-12)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    Kx = np.zeros(v.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2] = -kz, ky
    Kx[..., 1, 0], Kx[..., 1, 2] = kz, -kx
    Kx[..., 2, 0], Kx[..., 2, 1] = -ky, kx
    th = theta[..., None]
    eye = np.broadcast_to(np.eye(3), Kx.shape)
    return eye + np.sin(th) * Kx + (1 - np.cos(th)) * (Kx @ Kx)


def ray_rotation(t: np.ndarray) -> np.ndarray:
    """Rotation(s) (..., 3, 3) turning the optical axis (0, 0, 1) onto the direction of ``t`` (..., 3)."""
    t = np.asarray(t, dtype=np.float64)
    d = t / np.linalg.norm(t, axis=-1, keepdims=True)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(np.broadcast_to(z, d.shape), d)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.clip(d[..., 2:3], -1.0, 1.0)
    angle = np.arctan2(s, c)
    rotvec = axis / np.maximum(s, 1e-12) * angle
    return axis_angle_to_matrix(rotvec)


def allocentric_to_egocentric(R_allo: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera-frame rotation (..., 3, 3) of an object with allocentric rotation ``R_allo`` at ``t`` (m)."""
    return ray_rotation(t) @ R_allo


def egocentric_to_allocentric(R_ego: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Inverse of :func:`allocentric_to_egocentric`."""
    return np.swapaxes(ray_rotation(t), -1, -2) @ R_ego


def project_points(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) of camera-frame points (..., 3) (metres, z > 0) through ``K`` (3, 3)."""
    p = np.asarray(points, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = p[..., 2:3]
    uv = p[..., :2] / z
    return np.stack([K[0, 0] * uv[..., 0] + K[0, 2], K[1, 1] * uv[..., 1] + K[1, 2]], axis=-1)


def uvz_to_translation(uvz: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Translations (..., 3) in metres from image centres and depths (..., 3) = (u px, v px, z m)."""
    uvz = np.asarray(uvz, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = uvz[..., 2]
    x = (uvz[..., 0] - K[0, 2]) / K[0, 0] * z
    y = (uvz[..., 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def translation_to_uvz(t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(u px, v px, z m) (..., 3) of translations (..., 3) in metres."""
    t = np.asarray(t, dtype=np.float64)
    uv = project_points(t, K)
    return np.concatenate([uv, t[..., 2:3]], axis=-1)


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) ``T_cam_obj`` from a rotation (3, 3) and a translation (3,) in metres."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rotation matrices (n, 3, 3) uniformly distributed on SO(3)."""
    q = rng.normal(size=(n, 4))
    return quaternion_to_matrix(normalize_quaternion(q))
