"""Object symmetries: how a model states them, and rotation distance modulo them (docs/algorithm.md §10.3).

A symmetry is a JSON-able dict, stored in a model's ``model.json`` (``object.symmetry``) and its codebook:

* ``{"type": "none"}``;
* ``{"type": "continuous", "axis": [x, y, z]}``: any turn about the unit ``axis`` (object frame, through the
  crop reference point) leaves the object's appearance unchanged (a can);
* ``{"type": "discrete", "rotations": [[r00, r01, ..., r22], ...]}``: each listed rotation (row-major 3×3,
  object frame, about the reference point; the identity not listed) leaves it unchanged (an egg box turned by
  180°). BOP's ``symmetries_discrete`` (4×4, mm) give these rotations: a symmetry maps the mesh onto itself,
  so its rotation part is what two poses of the object differ by.

Two rotations R_a, R_b of a symmetric object are the same pose when R_a = R_b · S for a symmetry S; the angle
between them is the smallest geodesic angle over the symmetries (:func:`symmetric_angle_deg`). Pure numpy.
"""

from __future__ import annotations

import numpy as np

from rbpose.common.geometry import rotation_angle_deg

__all__ = ["SymmetryError", "check_symmetry", "symmetry_rotations", "symmetric_angle_deg", "from_models_info"]

_MAX_DISCRETE = 64  # more than any real object has (a cube: 23)


class SymmetryError(ValueError):
    """A symmetry description that is not one of the three forms (module docstring)."""


def check_symmetry(sym: object, where: str = "symmetry") -> dict:
    """``sym`` validated and normalised (unit axis; rotations re-orthonormalised to 1e-6); the short forms
    ``"none"`` / ``"continuous_z"`` are accepted. Raises :class:`SymmetryError` naming ``where``."""
    if isinstance(sym, str):
        sym = {"type": "none"} if sym == "none" else {"type": "continuous", "axis": [0.0, 0.0, 1.0]}
    if not isinstance(sym, dict) or sym.get("type") not in ("none", "continuous", "discrete"):
        raise SymmetryError(f"{where}: symmetry must be {{'type': 'none'|'continuous'|'discrete', ...}}, got {sym!r}")
    if sym["type"] == "continuous":
        axis = np.asarray(sym.get("axis", []), dtype=np.float64)
        if axis.shape != (3,) or not np.isfinite(axis).all() or np.linalg.norm(axis) < 1e-9:
            raise SymmetryError(f"{where}: continuous symmetry needs a 3-vector axis, got {sym.get('axis')!r}")
        return {"type": "continuous", "axis": (axis / np.linalg.norm(axis)).tolist()}
    if sym["type"] == "discrete":
        try:
            rots = np.asarray(sym.get("rotations", []), dtype=np.float64).reshape(-1, 3, 3)
        except (TypeError, ValueError) as e:
            raise SymmetryError(f"{where}: discrete rotations must be lists of 9 numbers: {e}") from None
        if not 1 <= len(rots) <= _MAX_DISCRETE or not np.isfinite(rots).all():
            raise SymmetryError(f"{where}: a discrete symmetry needs 1 to {_MAX_DISCRETE} finite rotations, "
                                f"got {len(rots)}")
        err = np.abs(rots @ np.swapaxes(rots, 1, 2) - np.eye(3)).max()
        if err > 1e-3 or (np.linalg.det(rots) < 0).any():
            raise SymmetryError(f"{where}: discrete symmetry rotations must be rotations (|R Rᵀ − I| = {err:.1e})")
        u, _, vt = np.linalg.svd(rots)
        return {"type": "discrete", "rotations": [[round(float(x), 9) for x in R.reshape(-1)] for R in u @ vt]}
    return {"type": "none"}


def symmetry_rotations(sym: dict | None) -> np.ndarray:
    """The discrete symmetry group (G, 3, 3), identity first; only the identity for other types."""
    if sym and sym.get("type") == "discrete":
        return np.concatenate([np.eye(3)[None], np.asarray(sym["rotations"], np.float64).reshape(-1, 3, 3)])
    return np.eye(3)[None]


def symmetric_angle_deg(Ra: np.ndarray, Rb: np.ndarray, sym: dict | None) -> np.ndarray:
    """Angle (degrees) between rotations ``Ra`` and ``Rb`` (..., 3, 3), broadcast, of an object with symmetry
    ``sym``: the angle between the rotated axes for a continuous symmetry (turns about it are the same pose), the
    smallest geodesic angle between ``Ra`` and ``Rb · S`` over the symmetries S for a discrete one, else the
    geodesic angle. A scalar for single rotations."""
    Ra, Rb = np.asarray(Ra, np.float64), np.asarray(Rb, np.float64)
    if sym and sym.get("type") == "continuous":
        a = np.asarray(sym["axis"], np.float64)
        a = a / np.linalg.norm(a)
        cos = np.clip(np.sum((Ra @ a) * (Rb @ a), axis=-1), -1.0, 1.0)
        return np.degrees(np.arccos(cos))
    group = symmetry_rotations(sym)
    angles = rotation_angle_deg(Ra[..., None, :, :], Rb[..., None, :, :] @ group)
    return np.min(angles, axis=-1)


def from_models_info(entry: dict | None) -> dict:
    """The symmetry of a BOP ``models_info.json`` entry: its first continuous symmetry if any, else its discrete
    ones (rotation parts of ``symmetries_discrete``), else none."""
    entry = entry or {}
    cont = entry.get("symmetries_continuous") or []
    if cont:
        return check_symmetry({"type": "continuous", "axis": cont[0].get("axis")}, "symmetries_continuous[0]")
    disc = entry.get("symmetries_discrete") or []
    if disc:
        try:
            rots = [np.asarray(d, np.float64).reshape(4, 4)[:3, :3].reshape(-1).tolist() for d in disc]
        except ValueError as e:
            raise SymmetryError(f"symmetries_discrete: each must have 16 values: {e}") from None
        return check_symmetry({"type": "discrete", "rotations": rots}, "symmetries_discrete")
    return {"type": "none"}
