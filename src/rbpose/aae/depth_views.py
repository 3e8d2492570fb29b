"""The codebook's depth views: the rendered depth of every codebook rotation, for the depth likelihood
(docs/algorithm.md §18).

For each viewing direction of the codebook's grid (:mod:`rbpose.aae.so3_grid`, view-major like the codes) the
object is rendered once in the codebook geometry (:mod:`rbpose.aae.views`: ``center_m`` at (0, 0, d_render),
the crop of ``crop_side_px`` centred on the principal point) and its depth kept as the **offset from the
reference point's depth**, ``δ = d − d_render`` (metres), area-averaged over the covered part of each pixel
of a ``size`` × ``size`` grid (NaN where less than half the pixel is covered). A codebook rotation
``j = v · n_inplane + k`` is view ``v`` turned in the image plane by ``inplane_deg[k]`` — the same warp
(:func:`rbpose.aae.views.inplane_warp`) that made its code, applied to ``(δ · m, m)`` so that depth is never
blended with the empty background.

Seen from a particle's virtual crop camera at distance ``|t|`` (docs/algorithm.md §5), the object surface in
crop pixel (i, j) lies at distance ``|t| + δ(i, j)`` along the crop camera's axis (the same weak-perspective
approximation the codebook makes for colour).

413 views × 32² float16 = 0.85 MB per object at 10°; rendered in a few seconds and cached in
``<assets>/depth_views/`` on first use (never committed), keyed by the model folder's object, geometry and grid.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

__all__ = ["DepthViews", "DEPTH_VIEW_SIZE", "render_depth_views", "depth_views_location", "ensure_depth_views"]

DEPTH_VIEW_SIZE = 32
"""Side (px) of a depth view. The depth term averages over the RoI, so it needs far fewer pixels than the
encoder; 32² keeps a 100-particle request's depth work well below its encoding (docs/algorithm.md §18)."""

_FORMAT = 1
_MIN_COVER = 0.5


@dataclass
class DepthViews:
    """Depth offsets of one object's codebook views.

    offsets: (V, s, s) float16 metres, ``d − d_render`` in crop pixels, NaN off the object.
    inplane_deg: (n_inplane,) the grid's in-plane angles; rotation j is view ``j // n_inplane`` turned by
        ``inplane_deg[j % n_inplane]``.
    """

    offsets: np.ndarray
    inplane_deg: np.ndarray

    @property
    def size(self) -> int:
        """Number of codebook rotations M = V · n_inplane."""
        return int(self.offsets.shape[0] * self.inplane_deg.shape[0])

    @property
    def side(self) -> int:
        return int(self.offsets.shape[1])

    @cached_property
    def surface_depth_m(self) -> float:
        """How far (m) the reference point lies behind the visible surface around its projection, typically: the
        median over views of each view's median offset ``−δ`` in the central quarter of the crop (0 when no view
        covers it). A search on the observed surface puts its candidates this much behind it (docs/algorithm.md
        §18.5). Computed once per loaded views (~0.8 ms), not on every request that moves candidates."""
        s = self.side
        lo, hi = (3 * s) // 8, s - (3 * s) // 8
        centre = self.offsets[:, lo:hi, lo:hi].astype(np.float32).reshape(self.offsets.shape[0], -1)
        covered = np.isfinite(centre).any(axis=1)
        if not covered.any():
            return 0.0
        per_view = np.nanmedian(centre[covered], axis=1)
        return float(max(0.0, -np.median(per_view)))

    def templates(self, rotations: np.ndarray) -> np.ndarray:
        """Depth offsets (N, s, s) float32 (NaN off the object) of codebook rotations ``rotations`` (N,) int."""
        import torch

        from rbpose.aae.views import inplane_warp

        idx = np.asarray(rotations, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.size):
            raise ValueError(f"codebook rotation indices must lie in [0, {self.size}), got [{idx.min()}, {idx.max()}]")
        n_ip = self.inplane_deg.shape[0]
        views = self.offsets[idx // n_ip].astype(np.float32)
        mask = np.isfinite(views)
        stack = np.stack([np.where(mask, views, 0.0), mask.astype(np.float32)], axis=1)
        gammas = torch.from_numpy(self.inplane_deg[idx % n_ip].astype(np.float32))
        with torch.no_grad():
            warped = inplane_warp(torch.from_numpy(stack), gammas).numpy()
        return _covered_mean(warped[:, 0], warped[:, 1])

    def save(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part.npz")
        np.savez(tmp, offsets=self.offsets, inplane_deg=self.inplane_deg, format=np.int64(_FORMAT))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DepthViews:
        """Raises FileNotFoundError when missing, ValueError when damaged or of another format."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no depth views at {path}")
        try:
            with np.load(path) as z:
                if int(z["format"]) != _FORMAT:
                    raise ValueError(f"{path}: depth views of format {int(z['format'])}, expected {_FORMAT}")
                offsets, inplane = z["offsets"], z["inplane_deg"]
        except (OSError, KeyError, EOFError, ValueError) as exc:
            raise ValueError(f"{path}: damaged depth views ({exc})") from None
        if offsets.ndim != 3 or offsets.shape[1] != offsets.shape[2] or inplane.ndim != 1:
            raise ValueError(f"{path}: depth views of shape {offsets.shape} / {inplane.shape}")
        return cls(offsets, inplane.astype(np.float64))


def _depth_offsets(view_renderer, R: np.ndarray, size: int) -> np.ndarray:
    """Depth offsets (size, size) float16 of the view with rotation ``R`` (see the module docstring)."""
    import cv2

    g = view_renderer.geometry
    r = g.render_size
    out = view_renderer.renderer.render([(view_renderer.mesh, g.pose(R))], g.render_K(), width=r, height=r,
                                        depth_only=True)
    m = (out.depth > 0).astype(np.float32)
    dm = np.where(m > 0, out.depth - g.d_render_m, 0.0).astype(np.float32)
    area = (size, size)
    return _covered_mean(cv2.resize(dm, area, interpolation=cv2.INTER_AREA),
                         cv2.resize(m, area, interpolation=cv2.INTER_AREA)).astype(np.float16)


def _covered_mean(masked_sum: np.ndarray, cover: np.ndarray) -> np.ndarray:
    """Depth offsets (float32) from the resampled ``δ · m`` and object cover ``m`` (same shape): their ratio where
    at least half a pixel is covered, NaN elsewhere (so depth never blends with the empty background)."""
    out = np.full(cover.shape, np.nan, np.float32)
    ok = cover >= _MIN_COVER
    out[ok] = masked_sum[ok] / cover[ok]
    return out


def render_depth_views(view_renderer, spacing_deg: float, size: int = DEPTH_VIEW_SIZE,
                       progress: bool = False) -> DepthViews:
    """Depth views of the codebook grid with ``spacing_deg`` (``view_renderer``: a
    :class:`rbpose.aae.views.ViewRenderer` of the object in its codebook geometry)."""
    from tqdm import tqdm

    from rbpose.aae.so3_grid import make_rotation_grid

    grid = make_rotation_grid(spacing_deg)
    offsets = np.empty((grid.n_views, size, size), np.float16)
    for v in tqdm(range(grid.n_views), desc="depth views", unit="view", disable=not progress, leave=False):
        offsets[v] = _depth_offsets(view_renderer, grid.view_rotations[v], size)
    return DepthViews(offsets, grid.inplane_deg.astype(np.float64))


def depth_views_location(model_folder: str | os.PathLike, spacing_deg: float, size: int = DEPTH_VIEW_SIZE) -> Path:
    """The cache file of a model folder's depth views, named by the folder and a checksum of its object,
    codebook geometry, grid spacing and size (a retrained model on another mesh never meets old views)."""
    from rbpose.aae.model import read_model_json
    from rbpose.common.paths import depth_view_cache_dir

    meta = read_model_json(model_folder)
    key = json.dumps({"object": meta.get("object", {}).get("source"), "geometry": meta.get("geometry"),
                      "spacing_deg": float(spacing_deg), "size": int(size), "format": _FORMAT}, sort_keys=True)
    sha = hashlib.sha256(key.encode()).hexdigest()[:16]
    return depth_view_cache_dir() / f"{Path(model_folder).resolve().name}-{sha}.npz"


def ensure_depth_views(model_folder: str | os.PathLike, spacing_deg: float, size: int = DEPTH_VIEW_SIZE,
                       progress: bool = False) -> DepthViews:
    """The depth views of a model folder's codebook grid, rendered from its mesh into
    :func:`depth_views_location` on first use (file-locked; a damaged file is rebuilt)."""
    import logging

    from rbpose.aae.model import read_model_json
    from rbpose.aae.model_folder import geometry_from_meta
    from rbpose.aae.target_object import object_from_meta
    from rbpose.aae.views import ViewRenderer
    from rbpose.common.cache import load_or_build

    where = depth_views_location(model_folder, spacing_deg, size)

    def build() -> DepthViews:
        meta = read_model_json(model_folder)
        vr = ViewRenderer(object_from_meta(meta["object"]).render_mesh, geometry_from_meta(meta))
        try:
            views = render_depth_views(vr, spacing_deg, size, progress)
        finally:
            vr.close()
        views.save(where)
        return views

    return load_or_build(lambda: DepthViews.load(where), build, where.with_name(f".{where.name}.lock"),
                         logging.getLogger("rbpose.aae"))
