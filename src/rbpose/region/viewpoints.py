"""Sparse viewpoint model: contour points of an object's silhouette seen from many directions (docs/algorithm.md §15.1).

For each of ``V`` viewing directions (a Fibonacci sphere, body frame, pointing from the object's reference
point to the camera) the object's silhouette is rendered once; ``N`` points equally spaced along its outer
contour are kept with their surface point (body frame, metres), the contour normal (body frame unit vector,
pointing out of the silhouette) and how far the silhouette continues inside / the background outside along
that normal (metres). Arrays:

    directions (V, 3) float32 · centres (V, N, 3) float32 · normals (V, N, 3) float32
    fg_dist (V, N) float32 · bg_dist (V, N) float32 · center_m (3,) the reference point (body frame)

At 1,000 views × 200 points the model holds 6.4 MB (float32); it is built from the mesh alone in about a
minute on a CPU and cached beside the codebooks (:func:`ensure_viewpoint_model`), never committed.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ViewpointModel", "fibonacci_directions", "build_viewpoint_model", "ensure_viewpoint_model",
           "viewpoint_location", "VIEWPOINTS_NPZ", "DEFAULT_VIEWS", "DEFAULT_POINTS"]

VIEWPOINTS_NPZ = "viewpoints.npz"
DEFAULT_VIEWS = 1000
DEFAULT_POINTS = 200
# Views are rendered from this many diameters (format 3; 3.0 until format 2). From 3 d a face within ~10° of
# edge-on is seen on part of the object and not from the tracking distance, so its contour sat elsewhere: the
# refiner, started at the truth on a clean silhouette, left a box-shaped can 14° and 28 mm (3.5 %) off. 8 is the
# candidate of 3 / 6 / 8 / 10 / 12 with the smallest RMS range error on clean silhouettes (9 objects x 12
# rotations x 3.5 / 5 / 8 / 12 d: 0.37 / 0.31 / 0.29 / 0.32 / 0.33 %; RESULTS.md session 14).
_VIEW_DISTANCE_D = 8.0
_FORMAT = 3  # 3: views from _VIEW_DISTANCE_D; 2: contour depths extrapolated to the silhouette; 1: edge depths


def fibonacci_directions(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors (n, 3) on the sphere (Fibonacci lattice; spacing ≈ sqrt(4π/n) rad)."""
    if n < 2:
        raise ValueError(f"need at least 2 directions, got {n}")
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _look_from(direction: np.ndarray) -> np.ndarray:
    """Rotation R_cam_body (3, 3) of a camera on ``direction`` (body frame, unit) looking at the origin."""
    z = -direction / np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: camera axes in body coordinates


@dataclass
class ViewpointModel:
    """One object's sparse viewpoint model (module docstring for the arrays)."""

    object_name: str
    directions: np.ndarray
    centres: np.ndarray
    normals: np.ndarray
    fg_dist: np.ndarray
    bg_dist: np.ndarray
    center_m: np.ndarray
    diameter_m: float

    def __post_init__(self) -> None:
        v, n = self.centres.shape[:2]
        shapes = {"directions": (v, 3), "centres": (v, n, 3), "normals": (v, n, 3), "fg_dist": (v, n),
                  "bg_dist": (v, n), "center_m": (3,)}
        for name, shape in shapes.items():
            a = np.asarray(getattr(self, name), dtype=np.float32)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"viewpoint model {self.object_name}: {name} must be finite {shape}, "
                                 f"got {a.shape}")
            setattr(self, name, a)

    @property
    def n_views(self) -> int:
        return int(self.directions.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.centres.shape[1])

    def nbytes(self) -> int:
        return int(sum(getattr(self, k).nbytes for k in ("directions", "centres", "normals", "fg_dist",
                                                         "bg_dist")))

    def view_for(self, R: np.ndarray, t: np.ndarray) -> int:
        """Index of the stored view closest to the camera's direction for pose ``R`` (3, 3), ``t`` (3,) m
        (``T_cam_body``)."""
        cam_in_body = -np.asarray(R, np.float64).T @ np.asarray(t, np.float64) - self.center_m
        d = cam_in_body / max(float(np.linalg.norm(cam_in_body)), 1e-12)
        return int(np.argmax(self.directions @ d))

    def save(self, folder: str | os.PathLike) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / VIEWPOINTS_NPZ
        tmp = folder / (VIEWPOINTS_NPZ + ".part.npz")
        np.savez(tmp, directions=self.directions, centres=self.centres, normals=self.normals,
                 fg_dist=self.fg_dist, bg_dist=self.bg_dist, center_m=self.center_m,
                 meta=np.array(json.dumps({"format": _FORMAT, "object_name": self.object_name,
                                           "diameter_m": self.diameter_m})))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, folder: str | os.PathLike) -> ViewpointModel:
        path = Path(folder) / VIEWPOINTS_NPZ
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta.get("format") != _FORMAT:
                    raise ValueError(f"format {meta.get('format')} (this version reads {_FORMAT})")
                return cls(meta["object_name"], z["directions"], z["centres"], z["normals"], z["fg_dist"],
                           z["bg_dist"], z["center_m"], float(meta["diameter_m"]))
        except FileNotFoundError:
            raise
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
            raise ValueError(f"damaged viewpoint model {path}: {exc}") from exc


def _contour_points(mask: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``n_points`` pixel positions (n, 2) equally spaced along the outer contours of ``mask`` (H, W) bool,
    and outward unit normals (n, 2); None when the mask is empty."""
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contours = [c[:, 0, :].astype(np.float64) for c in contours if len(c) >= 8]
    if not contours:
        return None
    lengths = np.array([len(c) for c in contours], dtype=np.float64)
    picks = (np.arange(n_points) + 0.5) * lengths.sum() / n_points
    which = np.searchsorted(np.cumsum(lengths), picks, side="right")
    pts, nrm = np.empty((n_points, 2)), np.empty((n_points, 2))
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    h, w = mask.shape
    for k, (ci, s) in enumerate(zip(which, picks, strict=True)):
        c = contours[ci]
        j = int(s - starts[ci]) % len(c)
        tangent = c[(j + 3) % len(c)] - c[(j - 3) % len(c)]
        normal = np.array([tangent[1], -tangent[0]])
        normal /= max(float(np.linalg.norm(normal)), 1e-9)
        probe = np.round(c[j] + 3.0 * normal).astype(int)
        if 0 <= probe[0] < w and 0 <= probe[1] < h and mask[probe[1], probe[0]]:
            normal = -normal
        pts[k], nrm[k] = c[j], normal
    return pts, nrm


def _run_length(mask: np.ndarray, start: np.ndarray, step: np.ndarray, inside: bool, limit: int) -> np.ndarray:
    """Pixels (n,) walked from ``start`` (n, 2) along ``step`` (n, 2) while ``mask`` equals ``inside``."""
    h, w = mask.shape
    out = np.full(len(start), float(limit))
    alive = np.ones(len(start), bool)
    for k in range(1, limit + 1):
        p = np.round(start + k * step).astype(int)
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        val = np.zeros(len(start), bool)
        val[ok] = mask[p[ok, 1], p[ok, 0]]
        stop = alive & (val != inside)
        out[stop] = k
        alive &= ~stop
        if not alive.any():
            break
    return out


def _silhouette_depth(depth: np.ndarray, px: np.ndarray, n2: np.ndarray, diameter_m: float) -> np.ndarray:
    """Depth (n,) m of the silhouette at contour pixels ``px`` (n, 2) with outward normals ``n2`` (n, 2).

    A smooth surface recedes steeply towards its silhouette: at distance s inside it, its depth is about
    z_sil − a·√s. The edge pixel's centre lies ~0.5 px inside, its inward neighbour ~1.5 px, so
    z_sil ≈ z(0.5) + (z(0.5) − z(1.5)) · √0.5 / (√1.5 − √0.5). Taking the edge pixel's own depth (format 1) put
    each contour point up to several mm too near along the view's ray, which matters wherever the tracked view
    is seen from another distance or direction: the refiner then moved the object nearer, by 0.3–0.9 % of its
    depth at 5–12 diameters (measured on flat silhouettes of the soup can, mustard bottle and LM-O ape: mean
    over 8 rotations; −0.24 … +0.04 % with this). Where the surface does not recede there (the neighbour missing,
    not nearer, or nearer by more than 5 % of the diameter: a depth step) the edge pixel's own depth is kept."""
    h, w = depth.shape
    z = depth[px[:, 1].astype(int), px[:, 0].astype(int)].astype(np.float64)
    inner = np.rint(px - n2).astype(int)
    inner[:, 0] = np.clip(inner[:, 0], 0, w - 1)
    inner[:, 1] = np.clip(inner[:, 1], 0, h - 1)
    z_in = depth[inner[:, 1], inner[:, 0]].astype(np.float64)
    dz = z - z_in
    smooth = (z_in > 0) & (dz > 0) & (dz < 0.05 * diameter_m)
    return np.where(smooth, z + dz * math.sqrt(0.5) / (math.sqrt(1.5) - math.sqrt(0.5)), z)


def build_viewpoint_model(render_mesh, object_name: str, center_m: np.ndarray, diameter_m: float,
                          n_views: int = DEFAULT_VIEWS, n_points: int = DEFAULT_POINTS, image_px: int = 400,
                          renderer=None, progress: bool = True) -> ViewpointModel:
    """Render ``n_views`` silhouettes of ``render_mesh`` (a ``rbpose.scene.renderer.RenderMesh``) and keep
    ``n_points`` contour points each. ``center_m`` (3,) body-frame reference point, ``diameter_m`` metres."""
    from tqdm import tqdm

    from rbpose.scene.renderer import Renderer

    center = np.asarray(center_m, np.float64).reshape(3)
    dirs = fibonacci_directions(n_views)
    dist = _VIEW_DISTANCE_D * diameter_m
    f = 0.55 * image_px * dist / diameter_m
    c = (image_px - 1) / 2.0
    K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
    K_inv = np.linalg.inv(K)
    own = renderer is None
    renderer = Renderer(image_px, image_px, znear=0.25 * dist, zfar=4.0 * dist) if own else renderer
    centres = np.zeros((n_views, n_points, 3))
    normals = np.zeros((n_views, n_points, 3))
    fg = np.zeros((n_views, n_points))
    bg = np.zeros((n_views, n_points))
    try:
        for v in tqdm(range(n_views), desc=f"viewpoints {object_name}", unit="view", disable=not progress):
            R = _look_from(dirs[v])
            t = -R @ (center + dist * dirs[v])
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            depth = renderer.render([(render_mesh, T)], K, width=image_px, height=image_px,
                                    depth_only=True).depth
            mask = depth > 0
            found = _contour_points(mask, n_points)
            if found is None:
                raise ValueError(f"{object_name}: empty silhouette from direction {dirs[v]}")
            px, n2 = found
            z = _silhouette_depth(depth, px, n2, diameter_m)
            edge = px + 0.5 * n2
            X_cam = (np.c_[edge, np.ones(n_points)] @ K_inv.T) * z[:, None]
            centres[v] = (X_cam - t) @ R  # R^T (X - t)
            normals[v] = np.c_[n2, np.zeros(n_points)] @ R
            m_per_px = z / f
            fg[v] = _run_length(mask, px, -n2, True, image_px // 2) * m_per_px
            bg[v] = _run_length(mask, px + n2, n2, False, image_px // 2) * m_per_px
    finally:
        if own:
            renderer.close()
    return ViewpointModel(object_name, dirs, centres, normals, fg, bg, center, float(diameter_m))


def viewpoint_location(model_folder: str | os.PathLike) -> Path:
    """Where the viewpoint model of ``model_folder`` lives: its entry in the viewpoint cache, named by the
    folder and a checksum of the object description and reference point in its ``model.json`` (a model
    retrained on another mesh never meets an old viewpoint model). The entry may not exist yet."""
    import hashlib

    from rbpose.aae.model import read_model_json
    from rbpose.common.paths import viewpoint_cache_dir

    meta = read_model_json(model_folder)
    key = json.dumps({"object": meta.get("object", {}).get("source"),
                      "center_m": meta.get("geometry", {}).get("center_m"),
                      "format": _FORMAT, "views": DEFAULT_VIEWS, "points": DEFAULT_POINTS}, sort_keys=True)
    sha = hashlib.sha256(key.encode()).hexdigest()[:16]
    return viewpoint_cache_dir() / f"{Path(model_folder).resolve().name}-{sha}"


def ensure_viewpoint_model(model_folder: str | os.PathLike, progress: bool = True) -> ViewpointModel:
    """The viewpoint model of a model folder, built from its mesh into :func:`viewpoint_location` on first use
    (file-locked, so concurrent processes build it once; a damaged file is rebuilt)."""
    import logging

    from rbpose.aae.model import read_model_json
    from rbpose.aae.model_folder import geometry_from_meta
    from rbpose.aae.target_object import object_from_meta
    from rbpose.common.cache import load_or_build

    where = viewpoint_location(model_folder)
    logger = logging.getLogger("rbpose.region")

    def build() -> ViewpointModel:
        meta = read_model_json(model_folder)
        target = object_from_meta(meta["object"])
        center = np.asarray(geometry_from_meta(meta).center_m, np.float64)
        logger.warning("building the viewpoint model of %s into %s (once)", target.name, where)
        model = build_viewpoint_model(target.render_mesh, target.name, center, target.diameter_m, progress=progress)
        model.save(where)
        return model

    return load_or_build(lambda: ViewpointModel.load(where), build, where / f".{VIEWPOINTS_NPZ}.lock", logger)
