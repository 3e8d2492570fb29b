"""An object's discrete rotational symmetries found from its mesh (docs/algorithm.md §10.3): the rotations
that map its surface onto itself. Geometry only: whether the appearance is symmetric too is the object's
owner's statement (``rbpose object import --symmetry discrete``) or a dataset's (BOP ``models_info.json``);
this module finds *which* rotations. Shapes: meshes ``trimesh.Trimesh`` in any length unit."""

from __future__ import annotations

import numpy as np

__all__ = ["SYMMETRY_MAX_SURFACE_DISTANCE", "discrete_symmetries"]

SYMMETRY_MAX_SURFACE_DISTANCE = 0.025
"""A candidate rotation is a symmetry when the mean distance between the model's surface and its rotated copy
is below this fraction of the diameter. Measured on the eight LM-O models (surface samples, 180° / 120° / 90°
about the mesh and principal axes): eggbox 1.4 %, glue 1.0 % for 180° about z; every other object and
candidate ≥ 3.8 % (can, duck), most 4–8 %. The bound sits in the gap; colour (vertex colours of the nearest
points) did not separate them further and is not used."""


def _surface_samples(mesh, n: int) -> np.ndarray:
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(pts, dtype=np.float64)


def discrete_symmetries(mesh, diameter: float, n_points: int = 4000) -> tuple[list[np.ndarray], list[dict]]:
    """Discrete rotational symmetries (4, 4) of a centred mesh (same units as the mesh), and the evidence.

    Candidates: rotations by 360°/n, n ∈ {2, 3, 4}, about the mesh axes and the principal axes of the
    vertices, through the bounding-box centre. Each is scored by the mean symmetric nearest-neighbour distance
    between ``n_points`` surface samples and their rotated copy, as a fraction of ``diameter``; the best
    candidate below :data:`SYMMETRY_MAX_SURFACE_DISTANCE` is accepted with all its powers. Returns the
    non-identity transformations (BOP ``symmetries_discrete``) and the three best candidates (evidence).
    """
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    v = np.asarray(mesh.vertices, dtype=np.float64)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    pts = _surface_samples(mesh, n_points)
    tree = cKDTree(pts)
    _, eigvec = np.linalg.eigh(np.cov((v - v.mean(axis=0)).T))
    axes = {"x": np.eye(3)[0], "y": np.eye(3)[1], "z": np.eye(3)[2],
            **{f"principal_{i}": eigvec[:, i] for i in range(3)}}
    scored = []
    for axis_name, axis in axes.items():
        for order in (2, 3, 4):
            R = Rotation.from_rotvec(axis * (2 * np.pi / order)).as_matrix()
            q = (pts - centre) @ R.T + centre
            d_fwd, _ = tree.query(q)
            d_back, _ = cKDTree(q).query(pts)
            frac = 0.5 * (float(d_fwd.mean()) + float(d_back.mean())) / diameter
            scored.append((frac, axis_name, order, axis))
    scored.sort(key=lambda s: s[0])
    evidence = [{"axis": name, "order": order, "mean_surface_distance_fraction": round(frac, 5)}
                for frac, name, order, _ in scored[:3]]
    frac, _, order, axis = scored[0]
    if frac >= SYMMETRY_MAX_SURFACE_DISTANCE:
        return [], evidence
    out = []
    for k in range(1, order):
        R = Rotation.from_rotvec(axis * (2 * np.pi * k / order)).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ centre
        out.append(T)
    return out, evidence
