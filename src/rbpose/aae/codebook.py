"""The rotation codebook of one object: rotations, their codes and everything needed to reuse them.

This module is **numpy only** (the filter process loads it; it must never import torch).

A codebook lives in a model folder, or, for a model folder that ships only its encoder (to keep the shipped
models small), in the codebook cache (``rbpose.common.paths.codebook_cache_dir``), where
``rbpose.aae.codebook_build.ensure_codebook`` builds it from the encoder and the mesh on first use
(:func:`codebook_location`). Two files:

- ``codebook.npz``: ``quaternions`` (M, 4) float32 wxyz allocentric rotations (unit, ``w >= 0``),
  ``codes`` (M, D) float16 unit rows (the encoder's embedding of each rotation's rendered view),
  ``neighbours`` (M, k) int32 indices of each rotation's k nearest rotations (geodesic, ``q ≡ -q``), for
  rotation diffusion in the filter.
- ``codebook.json``: the scalars: ``object_name``, ``d_render_m`` (m), ``f_ref_px`` (px), ``crop_side_px``
  (px, in the reference camera), ``input_size`` (px), ``diameter_m`` (m), ``symmetry``, ``spacing_deg``,
  ``encoder_sha256``, ``training`` (config dict), ``git_revision``, ``format``.

The rendering geometry of entry j (docs/algorithm.md §4, docs/CONTRACTS.md): the object with rotation
``quaternions[j]`` and its reference point ``center_m`` at t = (0, 0, d_render_m), a camera of focal
``f_ref_px``, a square crop of side ``crop_side_px`` centred on the principal point, resized to
``input_size``.

**Reference point.** ``center_m`` (3,) is an object-frame point (metres), the bounding-box centre of the mesh;
the YCB meshes keep their google_16k frame whose origin lies near the bottom of the object, up to 12 cm
from its centre. Crops are centred on the projection of this point, so the translation that the filter's
particles carry is that of ``center_m``: ``t_center = t_origin + R_ego @ center_m`` (see
:meth:`RotationCodebook.center_translation` / :meth:`RotationCodebook.origin_translation`). Centring makes
the object fill the crop (about 1.1× its projected diameter instead of 2×) and matches a detector box centre.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["ModelFolderError", "RotationCodebook", "CODEBOOK_NPZ", "CODEBOOK_JSON", "Symmetry", "codebook_location"]

CODEBOOK_NPZ = "codebook.npz"
CODEBOOK_JSON = "codebook.json"
CODEBOOK_FORMAT = 1
_SCALAR_FIELDS = ("object_name", "d_render_m", "f_ref_px", "crop_side_px", "input_size", "diameter_m",
                  "symmetry", "spacing_deg", "encoder_sha256")


class ModelFolderError(ValueError):
    """A model folder (encoder weights, model.json, codebook) is missing, corrupt or inconsistent."""


# A symmetry description, JSON-able: {"type": "none"}, {"type": "continuous", "axis": [x, y, z]} or
# {"type": "discrete", "rotations": [[9 numbers], ...]} (rbpose.common.symmetry, object frame).
Symmetry = dict


def _check_symmetry(sym: object, where: str) -> dict:
    from rbpose.common.symmetry import SymmetryError, check_symmetry

    try:
        return check_symmetry(sym, where)
    except SymmetryError as e:
        raise ModelFolderError(str(e)) from None


def codebook_location(folder: str | os.PathLike) -> Path:
    """The folder holding the codebook files of the model folder ``folder``: ``folder`` itself when it ships
    them, else its entry in the codebook cache, named by the folder and the encoder checksum of its
    ``model.json`` (so a retrained encoder never meets an old codebook). The entry may not exist yet."""
    from rbpose.common.paths import codebook_cache_dir

    folder = Path(folder)
    ships = (folder / CODEBOOK_NPZ).is_file() or (folder / CODEBOOK_JSON).is_file()  # half of one: damaged
    if ships or not (folder / "model.json").is_file():
        return folder
    try:
        sha = str(json.loads((folder / "model.json").read_text())["encoder_sha256"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ModelFolderError(f"{folder / 'model.json'} is unreadable or lacks encoder_sha256: {e}") from e
    return codebook_cache_dir() / f"{folder.resolve().name}-{sha[:16]}"


@dataclass
class RotationCodebook:
    """Rotations (M, 4) wxyz allocentric, codes (M, D) float16 unit rows, neighbours (M, k) int32, geometry.

    ``crop_side_px`` is the crop side in the reference camera (focal ``f_ref_px``) at depth ``d_render_m``;
    for a particle at depth z (m) seen by a camera of focal f (px) use :meth:`crop_side_at`.
    """

    object_name: str
    quaternions: np.ndarray
    codes: np.ndarray
    neighbours: np.ndarray
    d_render_m: float
    f_ref_px: float
    crop_side_px: float
    input_size: int
    diameter_m: float
    symmetry: dict
    spacing_deg: float
    encoder_sha256: str
    training: dict = field(default_factory=dict)
    git_revision: str = "unknown"
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------------------------------------
    @property
    def size(self) -> int:
        """Number of rotations M."""
        return int(self.quaternions.shape[0])

    @property
    def code_dim(self) -> int:
        """Code dimension D."""
        return int(self.codes.shape[1])

    def rotation_matrices(self) -> np.ndarray:
        """Allocentric rotation matrices (M, 3, 3) float64."""
        from rbpose.common.geometry import quaternion_to_matrix

        return quaternion_to_matrix(self.quaternions.astype(np.float64))

    def crop_side_at(self, z_m: np.ndarray | float, f_cam_px: float) -> np.ndarray:
        """Crop side (px) for objects at depth ``z_m`` (m) in a camera of focal ``f_cam_px`` (docs/algorithm.md §5;
        :func:`rbpose.common.roi.crop_side_px`, which takes the camera's K)."""
        from rbpose.common.roi import crop_side_px
        from rbpose.proto.camera import Intrinsics

        return crop_side_px(z_m, Intrinsics(f_cam_px, f_cam_px, 0.0, 0.0), self)

    def center_translation(self, R_ego: np.ndarray, t_origin: np.ndarray) -> np.ndarray:
        """Camera-frame position (..., 3) of ``center_m`` for poses (R_ego (..., 3, 3), t_origin (..., 3)) m."""
        return np.asarray(t_origin, dtype=np.float64) + np.asarray(R_ego, dtype=np.float64) @ np.asarray(
            self.center_m, dtype=np.float64)

    def origin_translation(self, R_ego: np.ndarray, t_center: np.ndarray) -> np.ndarray:
        """``T_cam_obj`` translation (..., 3) m of the mesh origin from the tracked ``center_m`` position."""
        return np.asarray(t_center, dtype=np.float64) - np.asarray(R_ego, dtype=np.float64) @ np.asarray(
            self.center_m, dtype=np.float64)

    # ------------------------------------------------------------------------------------------------
    def validate(self, where: str = "codebook") -> None:
        """Raise :class:`ModelFolderError` naming the problem unless all arrays and fields are consistent."""
        q, c, nb = self.quaternions, self.codes, self.neighbours
        if not (isinstance(q, np.ndarray) and q.ndim == 2 and q.shape[1] == 4 and q.shape[0] > 0):
            raise ModelFolderError(f"{where}: quaternions must be (M, 4), got {getattr(q, 'shape', None)}")
        m = q.shape[0]
        if not (isinstance(c, np.ndarray) and c.ndim == 2 and c.shape[0] == m and c.shape[1] > 0):
            raise ModelFolderError(f"{where}: codes must be (M={m}, D), got {getattr(c, 'shape', None)}")
        if not (isinstance(nb, np.ndarray) and nb.ndim == 2 and nb.shape[0] == m):
            raise ModelFolderError(f"{where}: neighbours must be (M={m}, k), got {getattr(nb, 'shape', None)}")
        if not np.isfinite(q).all():
            raise ModelFolderError(f"{where}: quaternions contain NaN/inf")
        norms = np.linalg.norm(q.astype(np.float64), axis=1)
        if np.abs(norms - 1.0).max() > 1e-3:
            raise ModelFolderError(f"{where}: quaternions are not unit (|q| in [{norms.min():.4f}, {norms.max():.4f}])")
        if not np.isfinite(c.astype(np.float32)).all():
            raise ModelFolderError(f"{where}: codes contain NaN/inf")
        cn = np.linalg.norm(c.astype(np.float32), axis=1)
        if np.abs(cn - 1.0).max() > 1e-2:
            raise ModelFolderError(f"{where}: codes are not unit rows (norms in [{cn.min():.4f}, {cn.max():.4f}])")
        if nb.size and (nb.min() < 0 or nb.max() >= m):
            raise ModelFolderError(f"{where}: neighbour indices outside [0, {m})")
        if not isinstance(self.encoder_sha256, str) or len(self.encoder_sha256) != 64:
            raise ModelFolderError(f"{where}: encoder_sha256 missing or not a sha256 hex digest")
        for name in ("d_render_m", "f_ref_px", "crop_side_px", "diameter_m", "spacing_deg"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ModelFolderError(f"{where}: {name} must be a positive number, got {v!r}")
        if not isinstance(self.input_size, int) or self.input_size <= 0:
            raise ModelFolderError(f"{where}: input_size must be a positive integer, got {self.input_size!r}")
        self.symmetry = _check_symmetry(self.symmetry, where)
        cm = np.asarray(self.center_m, dtype=np.float64)
        if cm.shape != (3,) or not np.isfinite(cm).all():
            raise ModelFolderError(f"{where}: center_m must be a finite 3-vector (m), got {self.center_m!r}")
        self.center_m = tuple(float(x) for x in cm)

    # ------------------------------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike) -> None:
        """Write ``codebook.npz`` + ``codebook.json`` into ``folder`` (created if needed), atomically each."""
        self.validate()
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / (CODEBOOK_NPZ + ".part")
        with open(tmp, "wb") as f:
            # compressed: -23 % on disk (mostly the neighbour lists), +30 ms to load
            np.savez_compressed(f, quaternions=self.quaternions.astype(np.float32),
                                codes=self.codes.astype(np.float16), neighbours=self.neighbours.astype(np.int32))
        os.replace(tmp, folder / CODEBOOK_NPZ)
        meta = {
            "format": CODEBOOK_FORMAT,
            "object_name": self.object_name,
            "size": self.size,
            "code_dim": self.code_dim,
            "neighbours_k": int(self.neighbours.shape[1]),
            "d_render_m": float(self.d_render_m),
            "f_ref_px": float(self.f_ref_px),
            "crop_side_px": float(self.crop_side_px),
            "input_size": int(self.input_size),
            "diameter_m": float(self.diameter_m),
            "symmetry": self.symmetry,
            "spacing_deg": float(self.spacing_deg),
            "encoder_sha256": self.encoder_sha256,
            "training": self.training,
            "git_revision": self.git_revision,
            "center_m": list(self.center_m),
        }
        tmpj = folder / (CODEBOOK_JSON + ".part")
        tmpj.write_text(json.dumps(meta, indent=1, sort_keys=True))
        os.replace(tmpj, folder / CODEBOOK_JSON)

    @classmethod
    def load(cls, folder: str | os.PathLike) -> RotationCodebook:
        """Read and validate the codebook of a model folder (in it, or in the codebook cache:
        :func:`codebook_location`); :class:`ModelFolderError` names any problem."""
        model = Path(folder)
        if not model.is_dir():
            raise ModelFolderError(f"model folder {model} does not exist")
        folder = codebook_location(model)
        npz_path, json_path = folder / CODEBOOK_NPZ, folder / CODEBOOK_JSON
        for p in (npz_path, json_path):
            if not p.is_file():
                raise ModelFolderError(
                    f"model folder {model} has no codebook ({p} missing; run `rbpose codebook --model {model}`, "
                    "or start a GPU worker with it, which builds it)")
        try:
            meta = json.loads(json_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ModelFolderError(f"{json_path} is not valid JSON: {e}") from e
        missing = [k for k in _SCALAR_FIELDS if k not in meta]
        if missing:
            raise ModelFolderError(f"{json_path} lacks the fields {missing}")
        try:
            with np.load(npz_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in ("quaternions", "codes", "neighbours") if k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ModelFolderError(f"{npz_path} is truncated or not an npz archive ({type(e).__name__}: {e})") from e
        missing = [k for k in ("quaternions", "codes", "neighbours") if k not in arrays]
        if missing:
            raise ModelFolderError(f"{npz_path} lacks the arrays {missing}")
        try:
            cb = cls(
                object_name=str(meta["object_name"]),
                quaternions=arrays["quaternions"].astype(np.float32),
                codes=arrays["codes"].astype(np.float16),
                neighbours=arrays["neighbours"].astype(np.int32),
                d_render_m=float(meta["d_render_m"]),
                f_ref_px=float(meta["f_ref_px"]),
                crop_side_px=float(meta["crop_side_px"]),
                input_size=int(meta["input_size"]),
                diameter_m=float(meta["diameter_m"]),
                symmetry=meta["symmetry"],
                spacing_deg=float(meta["spacing_deg"]),
                encoder_sha256=str(meta["encoder_sha256"]),
                training=dict(meta.get("training", {})),
                git_revision=str(meta.get("git_revision", "unknown")),
                center_m=tuple(meta.get("center_m", (0.0, 0.0, 0.0))),
            )
        except (TypeError, ValueError) as e:
            raise ModelFolderError(f"{json_path} has a field of the wrong type: {e}") from e
        cb.validate(where=str(folder))
        return cb
