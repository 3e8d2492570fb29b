"""BOP-format datasets: the writer used by ``rbpose synth`` and the reader used by evaluation and sources.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    <root>/camera.json                           # optional: width, height, fx, fy, cx, cy, depth_scale
    <root>/models/models_info.json               # diameter, min_*, size_* (mm), symmetries_continuous
    <root>/models/obj_000005.ply                 # mm
    <root>/rbpose_objects.json                   # optional, ours: {"5": "006_mustard_bottle"}
    <root>/<split>/<scene:06d>/scene_camera.json # {"0": {"cam_K": [9, row-major], "depth_scale": 0.1}}
    <root>/<split>/<scene:06d>/scene_gt.json     # {"0": [{"cam_R_m2c": [9], "cam_t_m2c": [3, mm], "obj_id"}]}
    <root>/<split>/<scene:06d>/scene_gt_info.json# bbox_obj, bbox_visib, px_count_*, visib_fract
    <root>/<split>/<scene:06d>/rgb/000000.png    # or .jpg
    <root>/<split>/<scene:06d>/depth/000000.png  # uint16, depth_mm = value · depth_scale
    <root>/<split>/<scene:06d>/mask_visib/000000_000000.png  # optional

BOP stores millimetres; everything this module returns is in metres (``T_cam_obj`` (4, 4)).
Mandatory for reading: ``scene_camera.json`` and the ``rgb`` (or ``gray``) images. Everything else is
optional: a missing ``scene_gt.json`` gives frames without ground truth, a missing ``depth`` gives None.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rbpose.proto.camera import Intrinsics

__all__ = [
    "BopFormatError",
    "BopGt",
    "BopFrame",
    "BopScene",
    "BopDataset",
    "BopSceneWriter",
    "write_models",
    "models_info_entry",
    "read_ply_points",
    "orthonormalised",
]

DEFAULT_DEPTH_SCALE = 0.1  # mm per depth-png unit: 0.1 mm resolution, 6.5 m range


class BopFormatError(FileNotFoundError):
    """A mandatory file of a BOP dataset is missing (or a folder is not a BOP dataset)."""


def _read_json(path: Path, mandatory: bool = True):
    if not path.is_file():
        if mandatory:
            raise BopFormatError(f"missing mandatory BOP file {path}")
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from e


def _write_json(path: Path, data: dict) -> None:
    """Write a dict as JSON with one top-level key per line (compact, diff-friendly, like BOP's files)."""
    body = ",\n".join(f" {json.dumps(str(k))}: {json.dumps(v, separators=(', ', ': '))}" for k, v in data.items())
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("{\n" + body + "\n}\n")
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------------------
# Records


@dataclass
class BopGt:
    """One annotated object instance: BOP ``obj_id``, our object name (None if unknown), ``T_cam_obj``
    (4, 4) in metres, and the ``scene_gt_info`` entry (bbox_obj, bbox_visib, px_count_*, visib_fract) if any."""

    obj_id: int
    name: str | None
    T_cam_obj: np.ndarray
    info: dict | None = None

    @property
    def visib_fract(self) -> float | None:
        return None if self.info is None else self.info.get("visib_fract")


@dataclass
class BopFrame:
    """One image: rgb (H, W, 3) uint8, depth (H, W) float32 metres or None, K (3, 3), ground truth."""

    scene_id: int
    im_id: int
    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    gt: list[BopGt] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------------------
# Reading


GT_ROTATION_EXACT = 1e-6
"""Largest max |R Rᵀ − I| (and |det R − 1|) of a ground-truth rotation taken as it is stored (our own writer's
output stays far below it)."""
GT_ROTATION_REPAIRABLE = 2e-2
"""Largest deviation repaired by :func:`orthonormalised`: real BOP ground truth is stored with limited
precision (LM-O scene 2: max |R Rᵀ − I| 4.8e-3, det up to 1.0067). Beyond it the file is broken: ValueError."""


def orthonormalised(R: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation nearest to ``R`` (3, 3) in the Frobenius norm (SVD, det +1) and the deviation of ``R``
    from a rotation (max of |R Rᵀ − I| and |det R − 1|)."""
    R = np.asarray(R, dtype=np.float64)
    dev = max(float(np.abs(R @ R.T - np.eye(3)).max()), abs(float(np.linalg.det(R)) - 1.0))
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return U @ D @ Vt, dev


def _pose_from_gt(entry: dict) -> tuple[np.ndarray, bool]:
    """T_cam_obj (4, 4) m of one ``scene_gt`` entry and whether its rotation had to be re-orthonormalised."""
    R = np.asarray(entry["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
    t = np.asarray(entry["cam_t_m2c"], dtype=np.float64).reshape(3) / 1000.0
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError("cam_R_m2c / cam_t_m2c contain NaN or inf")
    repaired, dev = orthonormalised(R)
    if dev > GT_ROTATION_REPAIRABLE:
        raise ValueError(f"cam_R_m2c is not a rotation (deviation {dev:.3g} > {GT_ROTATION_REPAIRABLE})")
    T = np.eye(4)
    T[:3, :3] = repaired if dev > GT_ROTATION_EXACT else R
    T[:3, 3] = t
    return T, dev > GT_ROTATION_EXACT


def _read_image(path: Path) -> np.ndarray:
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise ValueError(f"cannot decode image {path}")
    return im


class BopScene:
    """One scene folder ``<split>/<scene:06d>``: iterate frames, or read one by image id."""

    def __init__(self, folder: str | os.PathLike, names: dict[int, str] | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise BopFormatError(f"BOP scene folder {self.folder} not found")
        self.scene_id = int(self.folder.name) if self.folder.name.isdigit() else 0
        self._camera = _read_json(self.folder / "scene_camera.json")
        self._gt = _read_json(self.folder / "scene_gt.json", mandatory=False) or {}
        self._gt_info = _read_json(self.folder / "scene_gt_info.json", mandatory=False) or {}
        self._names = names or {}
        # (image id, instance) of the ground-truth rotations re-orthonormalised on reading (real data)
        self.reorthonormalised: set[tuple[int, int]] = set()
        self.rgb_dir = next((self.folder / d for d in ("rgb", "gray") if (self.folder / d).is_dir()), None)
        if self.rgb_dir is None:
            raise BopFormatError(f"BOP scene {self.folder} has no rgb/ (or gray/) image folder")
        self._images = {int(p.stem): p for p in self.rgb_dir.iterdir()
                        if p.stem.isdigit() and p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif")}
        self.image_ids: list[int] = sorted(int(k) for k in self._camera if int(k) in self._images)
        if not self.image_ids:
            raise BopFormatError(f"BOP scene {self.folder}: no image listed in scene_camera.json exists in "
                                 f"{self.rgb_dir.name}/")

    def __len__(self) -> int:
        return len(self.image_ids)

    def __iter__(self) -> Iterator[BopFrame]:
        for im_id in self.image_ids:
            yield self.frame(im_id)

    def camera(self, im_id: int) -> tuple[np.ndarray, float]:
        """K (3, 3) (validated by :meth:`rbpose.proto.camera.Intrinsics.from_K`; ValueError naming the image)
        and depth_scale (mm per unit) of one image."""
        cam = self._camera.get(str(im_id))
        if cam is None:
            raise KeyError(f"image {im_id} not in {self.folder / 'scene_camera.json'}")
        try:
            K = Intrinsics.from_K(np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)).K
        except (ValueError, TypeError) as exc:
            raise ValueError(f"image {im_id} of {self.folder / 'scene_camera.json'}: cam_K: {exc}") from None
        return K, float(cam.get("depth_scale", 1.0))

    def ground_truth(self, im_id: int) -> list[BopGt]:
        """Annotated instances of one image (empty when the scene has no scene_gt.json)."""
        entries = self._gt.get(str(im_id), [])
        infos = self._gt_info.get(str(im_id), [])
        out = []
        for k, e in enumerate(entries):
            oid = int(e["obj_id"])
            try:
                T, repaired = _pose_from_gt(e)
            except ValueError as exc:
                raise ValueError(f"{self.folder / 'scene_gt.json'}, image {im_id}, instance {k}: {exc}") from None
            if repaired:
                self.reorthonormalised.add((im_id, k))
            out.append(BopGt(oid, self._names.get(oid), T, infos[k] if k < len(infos) else None))
        return out

    def frame(self, im_id: int, load_depth: bool = True) -> BopFrame:
        """Read one image with its depth (metres, None if absent), K and ground truth."""
        import cv2

        if im_id not in self._images:
            raise KeyError(f"image {im_id} not found in {self.rgb_dir}")
        im = _read_image(self._images[im_id])
        if im.ndim == 2:
            rgb = cv2.cvtColor(im, cv2.COLOR_GRAY2RGB)
        else:
            rgb = cv2.cvtColor(im[..., :3], cv2.COLOR_BGR2RGB)
        if rgb.dtype != np.uint8:
            rgb = (rgb / 256).astype(np.uint8)
        K, depth_scale = self.camera(im_id)
        depth = None
        if load_depth:
            dpath = self.folder / "depth" / f"{im_id:06d}.png"
            if dpath.is_file():
                raw = _read_image(dpath)
                depth = (raw.astype(np.float32) * np.float32(depth_scale / 1000.0))
        return BopFrame(self.scene_id, im_id, rgb, depth, K, self.ground_truth(im_id))

    def mask_visib(self, im_id: int, gt_index: int) -> np.ndarray | None:
        """Visible mask (H, W) bool of one annotated instance, or None when the dataset has none."""
        p = self.folder / "mask_visib" / f"{im_id:06d}_{gt_index:06d}.png"
        return (_read_image(p) > 0) if p.is_file() else None


class BopDataset:
    """A BOP dataset root (with ``models/`` and split folders), a split folder, or a single scene folder."""

    def __init__(self, root: str | os.PathLike, split: str = "test") -> None:
        root = Path(root)
        if not root.exists():
            raise BopFormatError(f"BOP dataset {root} not found")
        if (root / "scene_camera.json").is_file():  # a scene folder
            self.root, self.split_dir, self._scene_dirs = root.parent.parent, root.parent, [root]
        else:
            split_dir = root / split if (root / split).is_dir() else root
            # numbered folders are scenes even when broken, so that reading one names the missing file
            scenes = sorted(p for p in split_dir.iterdir()
                            if p.is_dir() and (p.name.isdigit() or (p / "scene_camera.json").is_file()))
            if not scenes:
                raise BopFormatError(
                    f"{root}: no BOP scenes found (expected {root}/{split}/<scene>/scene_camera.json)")
            self.root = root if split_dir != root else root.parent
            self.split_dir = split_dir
            self._scene_dirs = scenes
        self.split = self.split_dir.name
        info = _read_json(self.root / "models" / "models_info.json", mandatory=False)
        self.models_info: dict[int, dict] = {int(k): v for k, v in (info or {}).items()}
        self.names: dict[int, str] = self._object_names()

    def _object_names(self) -> dict[int, str]:
        names = _read_json(self.root / "rbpose_objects.json", mandatory=False)
        if names:
            return {int(k): v for k, v in names.items()}
        # Fall back to the registry's BOP ids (YCB-V ids for the YCB objects).
        from rbpose.scene.objects import list_objects

        return {o.bop_id: o.name for o in list_objects() if o.bop_id is not None}

    @property
    def scene_ids(self) -> list[int]:
        return [int(p.name) if p.name.isdigit() else i for i, p in enumerate(self._scene_dirs)]

    def scene(self, scene_id: int) -> BopScene:
        for sid, p in zip(self.scene_ids, self._scene_dirs, strict=True):
            if sid == scene_id:
                return BopScene(p, self.names)
        raise KeyError(f"scene {scene_id} not in {self.split_dir} (scenes: {self.scene_ids})")

    def scenes(self) -> Iterator[BopScene]:
        for p in self._scene_dirs:
            yield BopScene(p, self.names)

    def model_path(self, obj_id: int) -> Path:
        p = self.root / "models" / f"obj_{obj_id:06d}.ply"
        if not p.is_file():
            raise BopFormatError(f"model {p} not found")
        return p

    def model_points(self, obj_id: int) -> np.ndarray:
        """Model vertices (V, 3) in metres (BOP PLYs are in mm)."""
        return read_ply_points(self.model_path(obj_id)) / 1000.0

    def diameter_m(self, obj_id: int) -> float:
        if obj_id not in self.models_info:
            raise KeyError(f"object {obj_id} not in models_info.json of {self.root}")
        return float(self.models_info[obj_id]["diameter"]) / 1000.0


def read_ply_points(path: str | os.PathLike) -> np.ndarray:
    """Vertices (V, 3) float64 of a PLY file, in the file's units."""
    import trimesh

    m = trimesh.load(str(path), force="mesh", process=False)
    return np.asarray(m.vertices, dtype=np.float64)


# ---------------------------------------------------------------------------------------------------------
# Writing


def models_info_entry(info) -> dict:
    """BOP ``models_info.json`` entry (mm) for an :class:`~rbpose.scene.objects.ObjectInfo`."""
    mn = np.asarray(info.bbox_min_m) * 1000.0
    ext = np.asarray(info.extents_m) * 1000.0
    e = {
        "diameter": round(float(info.diameter_m * 1000.0), 4),
        "min_x": float(mn[0]), "min_y": float(mn[1]), "min_z": float(mn[2]),
        "size_x": float(ext[0]), "size_y": float(ext[1]), "size_z": float(ext[2]),
    }
    if info.symmetry == "continuous" and info.symmetry_axis is not None:
        off = np.zeros(3) if info.symmetry_offset_m is None else np.asarray(info.symmetry_offset_m) * 1000.0
        e["symmetries_continuous"] = [{"axis": [float(a) for a in info.symmetry_axis],
                                       "offset": [float(o) for o in off]}]
    return e


def write_models(root: str | os.PathLike, infos: Sequence, max_texture_px: int = 1024) -> Path:
    """Write ``models/models_info.json`` and ``models/obj_XXXXXX.ply`` (mm, vertex colours) for objects.

    Also writes ``rbpose_objects.json`` mapping BOP ids to our object names. Returns the models folder.
    """
    import trimesh

    from rbpose.scene.objects import load_mesh

    models = Path(root) / "models"
    models.mkdir(parents=True, exist_ok=True)
    info_path = models / "models_info.json"
    models_info = {int(k): v for k, v in (_read_json(info_path, mandatory=False) or {}).items()}
    names_path = Path(root) / "rbpose_objects.json"
    names = {int(k): v for k, v in (_read_json(names_path, mandatory=False) or {}).items()}
    for info in infos:
        if info.bop_id is None:
            raise ValueError(f"object {info.name} has no BOP id")
        mesh = load_mesh(info, max_texture_px=max_texture_px)
        colours = mesh.visual.to_color().vertex_colors if hasattr(mesh.visual, "to_color") else None
        out = trimesh.Trimesh(mesh.vertices * 1000.0, mesh.faces, process=False)
        if colours is not None and len(colours) == len(out.vertices):
            out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=colours)
        out.export(str(models / f"obj_{info.bop_id:06d}.ply"))
        models_info[info.bop_id] = models_info_entry(info)
        if info.symmetry == "discrete":  # the rotations that map the mesh (mm) onto itself (scene/symmetries.py)
            from rbpose.scene.symmetries import models_info_entries

            models_info[info.bop_id].update(models_info_entries(out, info.diameter_m * 1000.0))
        names[info.bop_id] = info.name
    _write_json(info_path, {str(k): models_info[k] for k in sorted(models_info)})
    _write_json(names_path, {str(k): names[k] for k in sorted(names)})
    return models


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


class BopSceneWriter:
    """Writes one scene ``<root>/<split>/<scene_id:06d>/`` frame by frame; :meth:`close` writes the JSONs.

    ``rgb_ext``: ``png`` or ``jpg``; ``depth_scale``: mm per depth-png unit; ``write_masks``: also write
    ``mask_visib/`` PNGs. JSON files are rewritten every ``flush_every`` frames so an interrupted run
    leaves a readable scene.
    """

    def __init__(self, root: str | os.PathLike, scene_id: int, split: str = "test", rgb_ext: str = "png",
                 depth_scale: float = DEFAULT_DEPTH_SCALE, write_masks: bool = True, jpg_quality: int = 95,
                 flush_every: int = 50) -> None:
        if rgb_ext not in ("png", "jpg"):
            raise ValueError(f"rgb_ext must be 'png' or 'jpg', got {rgb_ext!r}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", split):
            raise ValueError(f"invalid split name {split!r}")
        self.folder = Path(root) / split / f"{int(scene_id):06d}"
        for d in ("rgb", "depth") + (("mask_visib",) if write_masks else ()):
            (self.folder / d).mkdir(parents=True, exist_ok=True)
        self.rgb_ext, self.depth_scale, self.write_masks = rgb_ext, float(depth_scale), write_masks
        self.jpg_quality, self.flush_every = int(jpg_quality), int(flush_every)
        self._camera: dict[str, dict] = {}
        self._gt: dict[str, list] = {}
        self._gt_info: dict[str, list] = {}

    def add_frame(
        self,
        im_id: int,
        rgb: np.ndarray,
        depth_m: np.ndarray | None,
        K: np.ndarray,
        gts: Sequence[tuple[int, np.ndarray]],
        infos: Sequence[dict] | None = None,
        masks_visib: Sequence[np.ndarray] | None = None,
    ) -> None:
        """Add image ``im_id``: rgb (H, W, 3) uint8, depth (H, W) metres (0 = invalid), K (3, 3),
        gts [(obj_id, T_cam_obj (4, 4) m)], optional gt_info dicts and visible masks (H, W) bool."""
        import cv2

        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        K = Intrinsics.from_K(K).K
        name = f"{int(im_id):06d}"
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if self.rgb_ext == "jpg":
            params = [cv2.IMWRITE_JPEG_QUALITY, self.jpg_quality]
            ok = cv2.imwrite(str(self.folder / "rgb" / f"{name}.jpg"), bgr, params)
        else:
            ok = cv2.imwrite(str(self.folder / "rgb" / f"{name}.png"), bgr)
        if not ok:
            raise OSError(f"could not write image {name} in {self.folder}")
        if depth_m is not None:
            d = np.asarray(depth_m, dtype=np.float64)
            if d.shape != rgb.shape[:2]:
                raise ValueError(f"depth shape {d.shape} does not match rgb {rgb.shape[:2]}")
            units = np.round(np.nan_to_num(d, nan=0.0) * 1000.0 / self.depth_scale)
            cv2.imwrite(str(self.folder / "depth" / f"{name}.png"), np.clip(units, 0, 65535).astype(np.uint16))
        self._camera[str(int(im_id))] = {"cam_K": [float(x) for x in K.reshape(-1)],
                                         "depth_scale": self.depth_scale}
        entries = []
        for obj_id, T in gts:
            T = np.asarray(T, dtype=np.float64)
            entries.append({"cam_R_m2c": [float(x) for x in T[:3, :3].reshape(-1)],
                            "cam_t_m2c": [float(x) for x in T[:3, 3] * 1000.0], "obj_id": int(obj_id)})
        self._gt[str(int(im_id))] = entries
        if infos is not None:
            if len(infos) != len(entries):
                raise ValueError(f"{len(infos)} gt_info entries for {len(entries)} gt entries")
            self._gt_info[str(int(im_id))] = [dict(i) for i in infos]
        if self.write_masks and masks_visib is not None:
            for k, m in enumerate(masks_visib):
                png = (np.asarray(m) > 0).astype(np.uint8) * 255
                cv2.imwrite(str(self.folder / "mask_visib" / f"{name}_{k:06d}.png"), png)
        if self.flush_every and len(self._camera) % self.flush_every == 0:
            self.flush()

    def flush(self) -> None:
        """Write the scene JSON files for the frames added so far."""
        def ordered(d):
            return {k: d[k] for k in sorted(d, key=int)}

        _write_json(self.folder / "scene_camera.json", ordered(self._camera))
        _write_json(self.folder / "scene_gt.json", ordered(self._gt))
        if self._gt_info:
            _write_json(self.folder / "scene_gt_info.json", ordered(self._gt_info))

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> BopSceneWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def gt_info_entry(px_count_all: int, px_count_valid: int, px_count_visib: int,
                  bbox_obj: Sequence[int], bbox_visib: Sequence[int]) -> dict:
    """BOP ``scene_gt_info`` entry: pixel counts of the unoccluded mask, of it with valid depth, of the
    visible mask; boxes (x, y, w, h) px ([-1]*4 when empty). ``visib_fract`` = visib / all (0 if all = 0)."""
    return {
        "bbox_obj": [int(x) for x in bbox_obj],
        "bbox_visib": [int(x) for x in bbox_visib],
        "px_count_all": int(px_count_all),
        "px_count_valid": int(px_count_valid),
        "px_count_visib": int(px_count_visib),
        "visib_fract": float(px_count_visib / px_count_all) if px_count_all > 0 else 0.0,
    }


__all__ += ["gt_info_entry", "mask_bbox"]


def mask_bbox(mask: np.ndarray) -> list[int]:
    """(x, y, w, h) of a boolean mask (H, W); [-1, -1, -1, -1] when empty."""
    return _bbox(mask)
