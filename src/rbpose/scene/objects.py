"""The object registry: the YCB objects shipped through :mod:`rbpose.scene.assets` plus user-imported meshes.

An :class:`ObjectInfo` describes one rigid object: its mesh and texture files, its size (metres), its
symmetry and its BOP id. Every pose in rbpose (``T_cam_obj``) is expressed in **the mesh's own frame**:
meshes are never re-centred (the YCB scans keep their original google_16k frame, whose origin is near the
bottom of the object); ``ObjectInfo.center_m`` says where the bounding-box centre lies in that frame.

- :func:`get_object` / :func:`list_objects`: look up objects by name or BOP id.
- :func:`load_mesh`: a textured ``trimesh.Trimesh`` in metres, in the mesh's own frame.
- :func:`import_object`: store a user mesh (OBJ+MTL+texture, PLY with vertex colours, GLB/GLTF) under
  ``<assets>/objects/<name>/`` so it can be used like a YCB object.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import warnings
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from rbpose.scene.assets import assets_root, ycb_dir

__all__ = [
    "ObjectInfo",
    "UnknownObjectError",
    "MeshImportError",
    "UntexturedMeshWarning",
    "UNIT_SCALE",
    "YCB_OBJECTS",
    "get_object",
    "list_objects",
    "load_mesh",
    "import_object",
    "read_msh",
]

# Length units accepted for user meshes, as metres per unit.
UNIT_SCALE: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}
SYMMETRIES = ("none", "continuous", "discrete")
# Flat grey used for meshes without texture or colours (RGBA 0-255).
UNTEXTURED_GREY = (160, 160, 160, 255)
YCB_LICENSE = "YCB object scans: CC BY 4.0 (Calli et al.), via robohive 0.5.0 (Apache-2.0)"


class UnknownObjectError(KeyError):
    """No object with that name or BOP id; the message lists the known objects."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else "unknown object"


class MeshImportError(ValueError):
    """A mesh file is empty, broken or of an unsupported kind."""


class UntexturedMeshWarning(UserWarning):
    """The mesh has neither a texture nor vertex colours: it will render flat grey."""


@dataclass(frozen=True)
class ObjectInfo:
    """One rigid object.

    Attributes:
        name: unique object name (``006_mustard_bottle``).
        bop_id: object id in BOP data sets (YCB-V ids for YCB objects), or None.
        mesh_path: mesh file (``.msh`` for YCB, ``mesh.glb`` for imported objects).
        texture_path: texture image or None (imported meshes embed it in the GLB).
        units: length unit of the *stored* mesh file (always ``m`` here; user meshes are scaled at import).
        diameter_m: largest distance between two mesh points (m).
        symmetry: ``none`` | ``continuous`` | ``discrete``.
        symmetry_axis: unit axis (3,) in the mesh frame for a continuous symmetry, else None.
        symmetry_offset_m: a point (3,) on the symmetry axis, mesh frame (m), else None.
        bbox_min_m: minimum corner (3,) of the axis-aligned bounding box in the mesh frame (m).
        extents_m: side lengths (3,) of that bounding box (m).
        source: ``ycb`` or ``user``.
        license: attribution of the model.
        source_units: units of the file the user imported (``m`` for YCB).
    """

    name: str
    bop_id: int | None
    mesh_path: Path
    texture_path: Path | None
    units: str
    diameter_m: float
    symmetry: str
    symmetry_axis: tuple[float, float, float] | None
    symmetry_offset_m: tuple[float, float, float] | None
    bbox_min_m: tuple[float, float, float]
    extents_m: tuple[float, float, float]
    source: str = "ycb"
    license: str = YCB_LICENSE
    source_units: str = "m"
    extra: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def center_m(self) -> np.ndarray:
        """Bounding-box centre (3,) in the mesh frame, metres (the offset of the mesh from its origin)."""
        return np.asarray(self.bbox_min_m) + 0.5 * np.asarray(self.extents_m)

    def to_json(self) -> dict:
        """JSON-friendly dict (paths as strings)."""
        d = dataclasses.asdict(self)
        d["mesh_path"] = str(self.mesh_path)
        d["texture_path"] = None if self.texture_path is None else str(self.texture_path)
        return d


# ---------------------------------------------------------------------------------------------------------
# Built-in YCB objects (measured from the robohive 0.5.0 meshes; diameters as in /work/shared/DATA.md).
# name: (YCB-V BOP id, diameter mm, bbox min (m), extents (m), symmetry axis or None)
_YCB_TABLE: dict[str, tuple[int, float, tuple, tuple, tuple | None]] = {
    "002_master_chef_can": (1, 172.0, (-0.06831, -0.06095, -0.00019), (0.10253, 0.10238, 0.14018), (0, 0, 1)),
    "003_cracker_box": (2, 269.5, (-0.04879, -0.09616, -0.00324), (0.07180, 0.16404, 0.21344), None),
    "004_sugar_box": (3, 198.5, (-0.03221, -0.06379, 0.00003), (0.04950, 0.09416, 0.17601), None),
    "005_tomato_soup_can": (4, 120.5, (-0.04312, 0.05015, 0.00008), (0.06791, 0.06774, 0.10186), (0, 0, 1)),
    "006_mustard_bottle": (5, 196.5, (-0.06394, -0.05681, -0.00315), (0.09720, 0.06662, 0.19130), None),
    "007_tuna_fish_can": (6, 89.8, (-0.06883, -0.06490, -0.00322), (0.08556, 0.08554, 0.03354), (0, 0, 1)),
    "008_pudding_box": (7, 142.6, (-0.06846, -0.04526, -0.00050), (0.13794, 0.12876, 0.03889), None),
    "009_gelatin_box": (8, 114.0, (-0.06748, -0.05880, -0.00055), (0.08940, 0.10111, 0.03007), None),
    "010_potted_meat_can": (9, 129.5, (-0.08383, -0.05660, -0.00319), (0.10208, 0.06010, 0.08354), None),
    "035_power_drill": (15, 226.3, (-0.13806, -0.08317, -0.00317), (0.18421, 0.18751, 0.05729), None),
}
YCB_OBJECTS: tuple[str, ...] = tuple(_YCB_TABLE)


def _ycb_info(name: str, root: Path | None) -> ObjectInfo:
    bop_id, diam_mm, mn, ext, axis = _YCB_TABLE[name]
    d = ycb_dir(root)
    offset = None
    if axis is not None:
        # The cans' axis is the mesh z axis through the centre of their circular cross-section.
        c = np.asarray(mn) + 0.5 * np.asarray(ext)
        offset = (float(c[0]), float(c[1]), 0.0)
    return ObjectInfo(
        name=name,
        bop_id=bop_id,
        mesh_path=d / "meshes" / f"{name}.msh",
        texture_path=d / "textures" / f"{name}.png",
        units="m",
        diameter_m=diam_mm / 1000.0,
        symmetry="continuous" if axis is not None else "none",
        symmetry_axis=None if axis is None else tuple(float(a) for a in axis),
        symmetry_offset_m=offset,
        bbox_min_m=mn,
        extents_m=ext,
    )


def _objects_dir(root: str | os.PathLike | None) -> Path:
    return assets_root(root) / "objects"


def _user_objects(root: str | os.PathLike | None) -> dict[str, ObjectInfo]:
    out: dict[str, ObjectInfo] = {}
    d = _objects_dir(root)
    if not d.is_dir():
        return out
    for js in sorted(d.glob("*/object.json")):
        try:
            info = _info_from_json(json.loads(js.read_text()), js.parent)
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            warnings.warn(f"ignoring broken object description {js}: {e}", stacklevel=3)
            continue
        out[info.name] = info
    return out


def _info_from_json(d: dict, folder: Path) -> ObjectInfo:
    tex = d.get("texture_path")
    return ObjectInfo(
        name=d["name"],
        bop_id=d.get("bop_id"),
        mesh_path=folder / Path(d["mesh_path"]).name,
        texture_path=None if tex is None else folder / Path(tex).name,
        units=d.get("units", "m"),
        diameter_m=float(d["diameter_m"]),
        symmetry=d.get("symmetry", "none"),
        symmetry_axis=None if d.get("symmetry_axis") is None else tuple(d["symmetry_axis"]),
        symmetry_offset_m=None if d.get("symmetry_offset_m") is None else tuple(d["symmetry_offset_m"]),
        bbox_min_m=tuple(d["bbox_min_m"]),
        extents_m=tuple(d["extents_m"]),
        source=d.get("source", "user"),
        license=d.get("license", "user-provided"),
        source_units=d.get("source_units", "m"),
        extra=d.get("extra", {}),
    )


def list_objects(root: str | os.PathLike | None = None) -> list[ObjectInfo]:
    """All known objects: the YCB objects (even if not fetched yet) followed by user-imported ones."""
    r = None if root is None else Path(root)
    infos = [_ycb_info(n, r) for n in YCB_OBJECTS]
    infos += [i for n, i in _user_objects(root).items() if n not in _YCB_TABLE]
    return infos


def get_object(name_or_bop_id: str | int, root: str | os.PathLike | None = None) -> ObjectInfo:
    """Object by name (``006_mustard_bottle``, or a unique prefix such as ``006``) or BOP id (int)."""
    infos = list_objects(root)
    if isinstance(name_or_bop_id, int | np.integer):
        for i in infos:
            if i.bop_id == int(name_or_bop_id):
                return i
    elif isinstance(name_or_bop_id, str):
        key = name_or_bop_id.strip()
        for i in infos:
            if i.name == key:
                return i
        if key.isdigit() and len(key) <= 2:
            return get_object(int(key), root)
        matches = [i for i in infos if i.name.startswith(key)] if key else []
        if len(matches) == 1:
            return matches[0]
    else:
        raise TypeError(f"object must be a name (str) or BOP id (int), got {type(name_or_bop_id).__name__}")
    known = ", ".join(f"{i.name} (bop {i.bop_id})" for i in infos)
    raise UnknownObjectError(f"unknown object {name_or_bop_id!r}; known objects: {known}")


# ---------------------------------------------------------------------------------------------------------
# Mesh loading


def read_msh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read MuJoCo's legacy binary ``.msh``: vertices (V, 3) float32 m, uv (V, 2) float32, faces (F, 3) int32.

    Layout: int32 ``nv, nn, nt, nf``, float32 vertices (3·nv), normals (3·nn), texcoords (2·nt), int32
    faces (3·nf). The stored v coordinate is top-down; the returned ``uv`` is already flipped (v' = 1 − v)
    to the OpenGL / trimesh convention.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"mesh file {p} not found (run `rbpose assets fetch` for the YCB objects)")
    b = p.read_bytes()
    if len(b) < 16:
        raise MeshImportError(f"{p}: too short for a .msh file ({len(b)} bytes)")
    nv, nn, nt, nf = (int(x) for x in np.frombuffer(b[:16], np.int32))
    expected = 16 + 4 * (3 * nv + 3 * nn + 2 * nt + 3 * nf)
    if min(nv, nn, nt, nf) < 0 or expected != len(b) or nv == 0 or nf == 0:
        raise MeshImportError(f"{p}: not a valid .msh file (header {nv, nn, nt, nf}, {len(b)} bytes)")
    off = 16
    v = np.frombuffer(b, np.float32, 3 * nv, off).reshape(nv, 3)
    off += 12 * nv + 12 * nn
    uv = np.frombuffer(b, np.float32, 2 * nt, off).reshape(nt, 2).copy() if nt else np.zeros((nv, 2), np.float32)
    off += 8 * nt
    f = np.frombuffer(b, np.int32, 3 * nf, off).reshape(nf, 3)
    if nt and nt != nv:
        raise MeshImportError(f"{p}: per-vertex texture coordinates expected (nt {nt} != nv {nv})")
    if f.max() >= nv or f.min() < 0:
        raise MeshImportError(f"{p}: face index out of range")
    uv[:, 1] = 1.0 - uv[:, 1]
    return v.copy(), uv, f.copy()


@lru_cache(maxsize=16)
def _load_ycb_arrays(mesh_path: str, texture_path: str | None, max_texture_px: int | None):
    from PIL import Image

    v, uv, f = read_msh(mesh_path)
    img = None
    if texture_path is not None:
        if not Path(texture_path).is_file():
            raise FileNotFoundError(f"texture {texture_path} not found (run `rbpose assets fetch`)")
        img = Image.open(texture_path).convert("RGB")
        if max_texture_px is not None and max(img.size) > max_texture_px:
            img = img.resize((max_texture_px, max_texture_px), Image.Resampling.LANCZOS)
    return v, uv, f, img


def load_mesh(info: ObjectInfo | str | int, max_texture_px: int | None = None):
    """Textured ``trimesh.Trimesh`` of an object, in metres, in the mesh's own frame (never centred).

    ``max_texture_px`` downsizes large textures (the YCB ones are 4096²) to save memory and upload time.
    Meshes without texture get flat grey vertex colours.
    """
    import trimesh

    if not isinstance(info, ObjectInfo):
        info = get_object(info)
    if info.mesh_path.suffix == ".msh":
        v, uv, f, img = _load_ycb_arrays(
            str(info.mesh_path), None if info.texture_path is None else str(info.texture_path), max_texture_px)
        visual = trimesh.visual.TextureVisuals(uv=uv, image=img) if img is not None else None
        mesh = trimesh.Trimesh(vertices=v.astype(np.float64), faces=f, visual=visual, process=False)
        if img is None:
            mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=UNTEXTURED_GREY)
        return mesh
    if not info.mesh_path.is_file():
        raise FileNotFoundError(f"mesh file {info.mesh_path} of object {info.name} not found")
    mesh = _load_any(info.mesh_path)
    scale = UNIT_SCALE.get(info.units)
    if scale is None:
        raise ValueError(f"object {info.name}: unknown units {info.units!r}; use one of {sorted(UNIT_SCALE)}")
    if scale != 1.0:
        mesh.apply_scale(scale)
    if max_texture_px is not None and isinstance(mesh.visual, trimesh.visual.TextureVisuals):
        img = _texture_image(mesh)
        if img is not None and max(img.size) > max_texture_px:
            from PIL import Image

            mesh.visual.material.image = img.resize((max_texture_px, max_texture_px), Image.Resampling.LANCZOS)
    return mesh


# ---------------------------------------------------------------------------------------------------------
# Import of user meshes

_MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def _load_any(path: Path):
    """Load a mesh file into one ``trimesh.Trimesh`` (scene nodes flattened with their transforms)."""
    import trimesh

    if path.stat().st_size == 0:
        raise MeshImportError(f"{path}: file is empty")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many kinds of errors for broken files
        raise MeshImportError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise MeshImportError(f"{path}: no triangles found (empty or not a surface mesh)")
    if not np.all(np.isfinite(loaded.vertices)):
        raise MeshImportError(f"{path}: vertices contain NaN or infinite values")
    return loaded


def _texture_image(mesh):
    mat = getattr(mesh.visual, "material", None)
    if mat is None:
        return None
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    return img


def _has_appearance(mesh) -> bool:
    import trimesh

    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        return vis.uv is not None and _texture_image(mesh) is not None
    if isinstance(vis, trimesh.visual.ColorVisuals):
        return vis.kind in ("vertex", "face")
    return False


def _diameter(vertices: np.ndarray) -> float:
    """Largest distance (m) between two points of the mesh (on its convex hull)."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    v = np.asarray(vertices, dtype=np.float64)
    try:
        pts = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):
        pts = v  # flat or degenerate mesh
    if len(pts) > 4000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 4000, replace=False)]
    return float(pdist(pts).max()) if len(pts) > 1 else 0.0


def _check_import_request(src: Path, name: str, units: str, symmetry: str,
                          symmetry_axis: tuple[float, float, float] | None) -> None:
    """Refuse, with a clear error, an import that cannot be done (missing file, format, units, name, symmetry)."""
    if not src.is_file():
        raise FileNotFoundError(f"mesh file {src} not found")
    if src.suffix.lower() not in _MESH_SUFFIXES:
        raise MeshImportError(f"{src}: unsupported mesh format {src.suffix!r}; use one of {_MESH_SUFFIXES}")
    if units not in UNIT_SCALE:
        raise ValueError(f"unknown units {units!r}; use one of {sorted(UNIT_SCALE, key=UNIT_SCALE.get)}")
    if not _NAME_RE.match(name or ""):
        raise ValueError(f"invalid object name {name!r}: letters, digits, '_', '-', '.'; at most 64 characters")
    if name in _YCB_TABLE:
        raise ValueError(f"object name {name!r} is a built-in YCB object; choose another name")
    if symmetry not in SYMMETRIES:
        raise ValueError(f"symmetry must be one of {SYMMETRIES}, got {symmetry!r}")
    if symmetry == "continuous" and symmetry_axis is None:
        raise ValueError("a continuous symmetry needs symmetry_axis (3 numbers, mesh frame)")


def _normalise_appearance(mesh, src: Path, name: str) -> None:
    """Flat grey (with an :class:`UntexturedMeshWarning`) for a mesh without texture or colours; a texture made a
    PBR base-colour image so the GLB keeps it."""
    import trimesh

    if not _has_appearance(mesh):
        warnings.warn(
            f"{src.name}: no texture or vertex colours; object {name!r} will render flat grey",
            UntexturedMeshWarning, stacklevel=3)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=UNTEXTURED_GREY)
    elif isinstance(mesh.visual, trimesh.visual.TextureVisuals):
        img = _texture_image(mesh)
        mesh.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv, image=img.convert("RGB"))


def _symmetry_axis(symmetry_axis, centre: np.ndarray) -> tuple[tuple | None, tuple | None]:
    """The unit symmetry axis and its offset (the bounding-box centre, m), or (None, None) without an axis."""
    if symmetry_axis is None:
        return None, None
    a = np.asarray(symmetry_axis, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise ValueError(f"symmetry_axis must be 3 finite numbers, not all zero; got {symmetry_axis!r}")
    return tuple(float(x) for x in a / np.linalg.norm(a)), tuple(float(x) for x in centre)


def import_object(
    mesh_path: str | os.PathLike,
    name: str,
    units: str = "m",
    root: str | os.PathLike | None = None,
    symmetry: str = "none",
    symmetry_axis: tuple[float, float, float] | None = None,
    bop_id: int | None = None,
    overwrite: bool = False,
) -> ObjectInfo:
    """Store a user mesh as object ``name`` under ``<assets>/objects/<name>/`` and return its info.

    ``mesh_path``: OBJ (+MTL + texture next to it), PLY (vertex colours), GLB/GLTF, STL or OFF.
    ``units``: unit of the file's coordinates (``m``, ``cm``, ``mm``, ``in``, ``ft``); the stored mesh is in
    metres. The mesh frame is kept as is (no centring), so poses refer to the file's own origin and axes.
    A mesh without texture or colours is stored flat grey with an :class:`UntexturedMeshWarning`.
    ``bop_id`` defaults to the next free id >= 100.
    """
    src = Path(mesh_path)
    _check_import_request(src, name, units, symmetry, symmetry_axis)
    folder = _objects_dir(root) / name
    if folder.exists() and not overwrite:
        raise FileExistsError(f"object {name!r} already exists in {folder}; pass overwrite=True to replace it")

    mesh = _load_any(src)
    mesh.apply_scale(UNIT_SCALE[units])
    _normalise_appearance(mesh, src, name)

    existing = [i.bop_id for i in list_objects(root) if i.bop_id is not None and i.name != name]
    if bop_id is None:
        bop_id = max([99] + [b for b in existing if b >= 100]) + 1
    elif bop_id in existing:
        raise ValueError(f"bop_id {bop_id} is already used by another object")

    mn = mesh.vertices.min(axis=0)
    ext = mesh.vertices.max(axis=0) - mn
    axis, offset = _symmetry_axis(symmetry_axis, mn + 0.5 * ext)

    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    mesh.export(str(tmp / "mesh.glb"))
    info = ObjectInfo(
        name=name,
        bop_id=int(bop_id),
        mesh_path=folder / "mesh.glb",
        texture_path=None,
        units="m",
        diameter_m=_diameter(mesh.vertices),
        symmetry=symmetry,
        symmetry_axis=axis,
        symmetry_offset_m=offset,
        bbox_min_m=tuple(float(x) for x in mn),
        extents_m=tuple(float(x) for x in ext),
        source="user",
        license="user-provided",
        source_units=units,
        extra={"imported_from": str(src.resolve()), "faces": int(len(mesh.faces))},
    )
    d = info.to_json()
    d["mesh_path"] = "mesh.glb"
    (tmp / "object.json").write_text(json.dumps(d, indent=1))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return info
