"""The object a model is trained for: from the object registry (YCB, imported meshes) or a mesh file."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["TargetObject", "resolve_object", "object_from_meta"]


@dataclass
class TargetObject:
    """An object ready to render.

    ``vertices`` (V, 3) metres in the mesh frame; ``diameter_m``; ``symmetry`` (a :mod:`rbpose.common.symmetry`
    description: none, continuous about an axis, or discrete rotations); ``render_mesh`` a
    ``rbpose.scene.renderer.RenderMesh``; ``source`` the JSON description stored in model.json to find the mesh again.
    """

    name: str
    diameter_m: float
    symmetry: dict
    vertices: np.ndarray
    render_mesh: object
    source: dict

    def to_json(self) -> dict:
        return {"name": self.name, "diameter_m": self.diameter_m, "symmetry": self.symmetry, "source": self.source}


def _diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (m), over the convex hull's vertices."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    v = np.asarray(vertices, dtype=np.float64)
    try:
        v = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):
        pass
    if len(v) > 4000:
        v = v[np.random.default_rng(0).choice(len(v), 4000, replace=False)]
    return float(pdist(v).max())


def resolve_object(name: str | None = None, mesh_path: str | os.PathLike | None = None, units: str = "m",
                   mesh_name: str | None = None) -> TargetObject:
    """The object called ``name`` in ``rbpose.scene.objects`` (YCB objects fetched on demand), or the mesh
    file ``mesh_path`` in ``units`` (``mm``, ``m``, ...), called ``mesh_name`` (default: the file's stem).
    Exactly one of ``name`` and ``mesh_path`` must be given. A mesh inside the assets folder is also recorded
    by its path relative to that folder, so a model folder re-opens it on another machine."""
    from rbpose.scene.objects import UNIT_SCALE, get_object, load_mesh
    from rbpose.scene.renderer import RenderMesh

    if (name is None) == (mesh_path is None):
        raise ValueError("give exactly one of an object name (--object) or a mesh file (--mesh)")
    if name is not None:
        info = get_object(name)
        if info.source == "ycb" and not Path(info.mesh_path).is_file():
            from rbpose.scene.assets import ensure_assets

            ensure_assets()
        mesh = load_mesh(info, max_texture_px=2048)
        sym = {"type": "none"}
        if info.symmetry == "continuous" and info.symmetry_axis is not None:
            sym = {"type": "continuous", "axis": [float(a) for a in info.symmetry_axis]}
        elif info.symmetry == "discrete":
            sym = _discrete_from_mesh(mesh, float(info.diameter_m), info.name)
        return TargetObject(info.name, float(info.diameter_m), sym, np.asarray(mesh.vertices, np.float64),
                            RenderMesh.from_trimesh(mesh, info.name), {"kind": "registry", "name": info.name})
    import trimesh

    path = Path(mesh_path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {path} not found")
    if units not in UNIT_SCALE:
        raise ValueError(f"unknown units {units!r}; use one of {sorted(UNIT_SCALE)}")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many kinds of errors for broken files
        raise ValueError(f"cannot read mesh {path}: {type(e).__name__}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path} holds no triangle mesh")
    mesh.apply_scale(UNIT_SCALE[units])
    v = np.asarray(mesh.vertices, np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"{path}: vertices contain NaN or infinite values")
    from rbpose.scene.assets import assets_root

    source = {"kind": "mesh", "path": str(path.resolve()), "units": units}
    if path.resolve().is_relative_to(assets_root()):
        source["asset"] = path.resolve().relative_to(assets_root()).as_posix()
    label = mesh_name or path.stem
    sym = _bop_symmetry(path)
    return TargetObject(label, _diameter(v), sym, v, RenderMesh.from_trimesh(mesh, label), source)


def _discrete_from_mesh(mesh, diameter_m: float, name: str) -> dict:
    """The rotations of an object declared discretely symmetric, found from its mesh (m)
    (:func:`rbpose.scene.symmetries.discrete_symmetries`); none found: a warning, and no symmetry."""
    import logging

    from rbpose.common.symmetry import check_symmetry
    from rbpose.scene.symmetries import discrete_symmetries

    found, evidence = discrete_symmetries(mesh, diameter_m)
    if not found:
        logging.getLogger("rbpose.train").warning(
            "%s is declared discretely symmetric but no rotation maps its mesh onto itself (best: %s); "
            "trained without a symmetry", name, evidence[:1])
        return {"type": "none"}
    return check_symmetry({"type": "discrete", "rotations": [T[:3, :3].reshape(-1).tolist() for T in found]}, name)


def _bop_symmetry(mesh_path: Path) -> dict:
    """The symmetry a BOP dataset states for its model ``.../models/obj_NNNNNN.ply`` (the ``models_info.json``
    beside it; :func:`rbpose.common.symmetry.from_models_info`), else none."""
    import json
    import re

    from rbpose.common.symmetry import from_models_info

    match = re.fullmatch(r"obj_(\d+)", mesh_path.stem)
    info_path = mesh_path.parent / "models_info.json"
    if match is None or not info_path.is_file():
        return {"type": "none"}
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{info_path} is unreadable: {e}") from None
    return from_models_info(info.get(str(int(match.group(1)))))


def object_from_meta(obj: dict) -> TargetObject:
    """Re-open the object described by model.json's ``object`` entry."""
    src = obj.get("source", {})
    if src.get("kind") == "mesh":
        # a mesh from the assets folder is looked up in this machine's assets folder (the absolute path is the
        # training machine's); any other mesh at the path it was trained from
        path = Path(src["path"])
        if src.get("asset"):
            from rbpose.scene.assets import assets_root

            path = assets_root() / src["asset"]
        t = resolve_object(mesh_path=path, units=src.get("units", "m"), mesh_name=obj.get("name"))
    else:
        t = resolve_object(name=src.get("name", obj.get("name")))
    t.symmetry = obj.get("symmetry", t.symmetry)
    t.diameter_m = float(obj.get("diameter_m", t.diameter_m))
    t.name = obj.get("name", t.name)
    return t
