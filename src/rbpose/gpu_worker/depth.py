"""The depth measurement: how well each particle's RoI depth agrees with its rendered view
(docs/algorithm.md §18).

For particle i at translation ``t_i`` (the codebook reference point, camera frame, m) and codebook rotation
``r_i`` (its best colour match, the reply's ``top_idx[:, 0]``), the expected surface in crop pixel (a, b) of
its virtual crop camera is at distance ``|t_i| + δ_r(a, b)`` along that camera's axis (the depth views,
:mod:`rbpose.aae.depth_views`). The observed depth ``z`` of the frame pixel the crop pixel samples (nearest)
is turned into the same distance: ``z · (K⁻¹ (x, y, 1)) · t_i / |t_i|``. Over the pixels where the object
should be, each contributes an error ``e``:

- observed within ``tau`` of the expected surface (visible): ``e = min(|Δ| / scale, 1)``;
- observed nearer by more than ``tau`` (an occluder in front): ``e = occluded_error`` (0.5: it neither
  confirms nor refutes the particle, and a particle hidden wholly behind something scores below a visible
  match);
- observed farther by more than ``tau``, or no reading (the sensor sees past where the object should be, or
  nothing): ``e = 1``.

The particle's depth score is ``1 − mean e`` in [0, 1]; :data:`NO_DEPTH` (−1) when the RoI holds no depth
reading at all. The filter turns scores into a likelihood relative to the frame's best
(``rbpose.filter_worker.likelihood.depth_log_likelihood``). PoseRBPF's RGB-D score uses ``tau`` 3 cm and
``scale`` 2 cm, counting occluded pixels as misses; the constants here are the worker's (:class:`DepthParams`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rbpose.common.roi import (
    CropGeometry,
    HasCropGeometry,
    camera,
    check_translations,
    crop_homographies,
    roi_centres_and_sides,
)

from .on_demand import BuiltOnDemand

log = logging.getLogger("rbpose.gpu_worker.depth")

__all__ = ["NO_DEPTH", "DepthParams", "observed_ranges", "depth_agreement", "depth_scores", "TemplateCache",
           "DepthScoring", "on_surface"]

NO_DEPTH = -1.0
"""A particle's depth score when its RoI holds no depth reading: no information (the filter ignores it)."""


@dataclass(frozen=True)
class DepthParams:
    """tau_m: the visibility band around the expected surface (m); scale_m: the error that counts as a full
    miss (m); occluded_error: what a pixel with an occluder in front costs (0..1); ring_px: the width (depth-view
    pixels) of the ring outside the silhouette where the surface must end (0: no ring)."""

    tau_m: float = 0.03
    scale_m: float = 0.02
    occluded_error: float = 0.5
    ring_px: int = 2


def _sample_grid(size: int, input_size: int) -> np.ndarray:
    """Homogeneous crop coordinates (3, size²) (in the ``input_size`` crop's pixels) of a ``size`` grid's
    pixel centres, row-major (row = y)."""
    q = (np.arange(size) + 0.5) * (input_size / size) - 0.5
    yy, xx = np.meshgrid(q, q, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel(), np.ones(size * size)])


def observed_ranges(depth: np.ndarray, K: np.ndarray, translations: np.ndarray, geometry: HasCropGeometry,
                    size: int) -> np.ndarray:
    """Observed distances (N, size, size) float32 m along each particle's crop axis, 0 where the frame has
    no reading or the crop pixel falls outside the image.

    depth: (H, W) float32 m, 0 = no reading; K (3, 3); translations (N, 3) m, z > 0."""
    cam, t = camera(K), check_translations(translations)
    g = CropGeometry.of(geometry)
    n = t.shape[0]
    if n == 0:
        return np.zeros((0, size, size), np.float32)
    h, w = depth.shape
    maps = crop_homographies(cam, t, g)  # (N, 3, 3) crop pixel -> source pixel
    p = maps @ _sample_grid(size, g.input_size)  # (N, 3, P)
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    xi, yi = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    z = np.zeros(x.shape, np.float64)
    z[inside] = depth[yi[inside], xi[inside]]
    Kinv = np.linalg.inv(cam.K)
    a = t / np.linalg.norm(t, axis=1, keepdims=True)  # (N, 3) crop axes
    # K⁻¹ (x, y, 1) · a, for every sample: the ray's component along the axis (its z-component is 1)
    rx = Kinv[0, 0] * x + Kinv[0, 1] * y + Kinv[0, 2]
    ry = Kinv[1, 1] * y + Kinv[1, 2]
    along = rx * a[:, :1] + ry * a[:, 1:2] + a[:, 2:3]
    return (z * along).astype(np.float32).reshape(n, size, size)


def _ring_adjacent(surface: np.ndarray, ring_px: int) -> np.ndarray:
    """For every pixel of ``surface`` (N, s, s) (distances or offsets, NaN off the object), the farthest object
    value within ``ring_px`` pixels (a (2 ring_px + 1)² maximum filter), -inf where no object pixel is that near."""
    import torch

    k = 2 * ring_px + 1
    a = np.where(np.isfinite(surface), surface, -np.inf).astype(np.float32)
    with torch.no_grad():
        t = torch.from_numpy(np.ascontiguousarray(a))[:, None]
        return torch.nn.functional.max_pool2d(t, k, stride=1, padding=k // 2)[:, 0].numpy()


def depth_agreement(observed: np.ndarray, expected: np.ndarray, params: DepthParams = DepthParams(),
                    adjacent: np.ndarray | None = None) -> np.ndarray:
    """Depth scores (N,) float32 in [0, 1] (module docstring), :data:`NO_DEPTH` where a RoI has no reading.

    observed: (N, s, s) distances m, 0 = no reading (:func:`observed_ranges`); expected: (N, s, s) the expected
    surface's distances m, NaN off the object; adjacent: (N, s, s) the farthest expected distance within
    ``ring_px`` of each pixel (-inf where no object pixel is that near), computed from ``expected`` if None."""
    on_object = np.isfinite(expected)
    have = observed > 0
    diff = observed - np.where(on_object, expected, 0.0)
    visible = on_object & have & (np.abs(diff) <= params.tau_m)
    occluded = on_object & have & (diff < -params.tau_m)
    err = np.ones(observed.shape, np.float32)
    err[visible] = np.minimum(np.abs(diff[visible]) / params.scale_m, 1.0)
    err[occluded] = params.occluded_error
    counted = on_object.copy()
    if params.ring_px > 0:
        # The ring just outside the silhouette: the object's own surface must end there. Compared with the
        # farthest object pixel next to it: farther, or no reading (a stereo shadow beside a depth step), is the
        # background behind (0); the same surface continuing is a miss (1); nearer is an occluder
        # (occluded_error).
        if adjacent is None:
            adjacent = _ring_adjacent(expected, params.ring_px)
        ring = ~on_object & np.isfinite(adjacent)
        d_ring = observed - np.where(ring, adjacent, 0.0)
        err[ring] = 0.0
        err[ring & have & (d_ring < -params.tau_m)] = params.occluded_error
        err[ring & have & (np.abs(d_ring) <= params.tau_m)] = 1.0
        counted |= ring
    n_obj = on_object.sum(axis=(1, 2))
    total = np.where(counted, err, 0.0).sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        score = 1.0 - total / counted.sum(axis=(1, 2))
    none = (n_obj == 0) | ~have.any(axis=(1, 2))
    return np.where(none, NO_DEPTH, np.clip(score, 0.0, 1.0)).astype(np.float32)


def on_surface(depth: np.ndarray, K: np.ndarray, translations: np.ndarray, geometry: HasCropGeometry,
               behind_m: float, window: float = 0.25) -> np.ndarray:
    """Translations (N, 3) float32 m moved along their camera rays onto the observed surface: depth ``z`` = the
    median reading in the central ``window`` (fraction of the side) of each one's RoI, plus ``behind_m`` (the
    reference point's depth behind the surface it shows, :attr:`rbpose.aae.depth_views.DepthViews.surface_depth_m`)
    (docs/algorithm.md §18.5). A translation whose window holds no reading is returned as it was.

    depth: (H, W) float32 m, 0 = no reading; K (3, 3); translations (N, 3) m, z > 0."""
    t = check_translations(translations).astype(np.float64)
    out = t.astype(np.float32)
    if t.shape[0] == 0:
        return out
    centres, sides = roi_centres_and_sides(K, t, geometry)
    h, w = depth.shape
    half = np.maximum(1.0, 0.5 * window * sides)
    x0 = np.clip(np.floor(centres[:, 0] - half), 0, w).astype(int)
    x1 = np.clip(np.ceil(centres[:, 0] + half) + 1, 0, w).astype(int)
    y0 = np.clip(np.floor(centres[:, 1] - half), 0, h).astype(int)
    y1 = np.clip(np.ceil(centres[:, 1] + half) + 1, 0, h).astype(int)
    for i in range(t.shape[0]):
        patch = depth[y0[i]:y1[i], x0[i]:x1[i]]
        readings = patch[patch > 0]
        if readings.size:
            z = float(np.median(readings)) + behind_m
            out[i] = t[i] * (z / t[i, 2])
    return out


class TemplateCache:
    """An object's depth templates per codebook rotation, warped once and kept: (s, s) offsets δ (NaN off the
    object) and their ``ring_px`` maximum filter (the ring's adjacent surface), float16, filled as rotations are
    first asked for (a tracked object visits few of its 14,868; at most 2 × 30 MB per object)."""

    def __init__(self, views, ring_px: int) -> None:
        self.views, self.ring_px = views, int(ring_px)
        m, s = views.size, views.side
        self._offsets = np.empty((m, s, s), np.float16)  # pages are only touched when filled
        self._adjacent = np.empty((m, s, s), np.float16)
        self._filled = np.zeros(m, bool)

    def __call__(self, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(offsets, adjacent) (N, s, s) float32 of codebook rotations ``rotations`` (N,) int."""
        idx = np.asarray(rotations, dtype=np.int64).reshape(-1)
        missing = np.unique(idx[~self._filled[idx]]) if idx.size else idx
        if missing.size:
            off = self.views.templates(missing)
            self._offsets[missing] = off
            if self.ring_px > 0:
                self._adjacent[missing] = _ring_adjacent(off, self.ring_px)
            self._filled[missing] = True
        return self._offsets[idx].astype(np.float32), self._adjacent[idx].astype(np.float32)


def depth_scores(views, depth: np.ndarray, K: np.ndarray, translations: np.ndarray, rotations: np.ndarray,
                 geometry: HasCropGeometry, params: DepthParams = DepthParams()) -> np.ndarray:
    """Depth scores (N,) float32 of particles ``translations`` (N, 3) m with codebook rotations ``rotations``
    (N,) int on the frame ``depth`` (H, W) m through ``K`` — ``views`` an object's :class:`TemplateCache` (or its
    :class:`rbpose.aae.depth_views.DepthViews`, warped afresh)."""
    t = check_translations(translations)
    cache = views if isinstance(views, TemplateCache) else TemplateCache(views, params.ring_px)
    observed = observed_ranges(depth, K, t, geometry, cache.views.side)
    offsets, adjacent = cache(rotations)
    dist = np.linalg.norm(t, axis=1)[:, None, None].astype(np.float32)
    return depth_agreement(observed, offsets + dist, params, adjacent + dist if params.ring_px > 0 else None)


class DepthScoring:
    """Depth views of the objects of ``folders`` ({object name: (model folder, grid spacing °)}), loaded or
    built on demand: one never built is rendered once in a background thread (a few seconds), and replies go
    without depth scores meanwhile."""

    def __init__(self, folders: dict[str, tuple[str | os.PathLike, float]], params: DepthParams = DepthParams(),
                 build: bool = True) -> None:
        from rbpose.aae.depth_views import DepthViews, depth_views_location, ensure_depth_views

        self.folders = {k: (Path(f), float(s)) for k, (f, s) in folders.items()}
        self.params = params
        self._views: BuiltOnDemand[TemplateCache] = BuiltOnDemand(
            self.folders,
            lambda name: TemplateCache(DepthViews.load(depth_views_location(*self.folders[name])), params.ring_px),
            lambda name: TemplateCache(ensure_depth_views(*self.folders[name]), params.ring_px),
            "depth views (depth term)", log, build_missing=build)
        self.counters = {"scored": 0, "unavailable": 0}

    def load_cached(self) -> list[str]:
        """Load the depth views already in the cache (no build); the objects that have them."""
        return self._views.preload()

    def views(self, name: str) -> TemplateCache | None:
        """The object's depth views (in their template cache), or None while they are missing (a build is then
        started)."""
        return self._views.get(name)

    def on_surface(self, name: str, depth: np.ndarray, K: np.ndarray, translations: np.ndarray,
                   geometry: HasCropGeometry) -> np.ndarray | None:
        """``translations`` (N, 3) m moved onto the observed surface (:func:`on_surface`), or None while the
        object's depth views (which say how far behind its surface its reference point lies) are not there."""
        views = self.views(name)
        if views is None:
            return None
        return on_surface(depth, K, translations, geometry, views.views.surface_depth_m)

    def score(self, name: str, depth: np.ndarray, K: np.ndarray, translations: np.ndarray, rotations: np.ndarray,
              geometry: HasCropGeometry, n_rotations: int) -> np.ndarray | None:
        """Depth scores (N,) float32 of one request, or None when the object's depth views are not there yet
        (or do not match its codebook of ``n_rotations``, or fail: logged; the reply then goes without)."""
        views = self.views(name)
        if views is None or views.views.size != n_rotations:
            if views is not None:
                log.warning("%s: depth views of %d rotations for a codebook of %d: no depth term", name,
                            views.views.size, n_rotations)
                self._views.drop(name)
            self.counters["unavailable"] += 1
            return None
        try:
            scores = depth_scores(views, depth, K, translations, rotations, geometry, self.params)
        except ValueError as exc:
            log.warning("%s: depth scoring failed (%s)", name, exc)
            self.counters["unavailable"] += 1
            return None
        self.counters["scored"] += 1
        return scores
