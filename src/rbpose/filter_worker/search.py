"""Where a track looks for its object without a detector: the global search's candidates (docs/algorithm.md
§11.3, §18.5).

A search scores a grid of image cells against the whole codebook. Without depth each cell is tried at every
depth of ``search_depths_m``; with depth (the track's last reply carried depth scores) the scorer moves each
cell's candidate onto the observed surface (``on_surface``), so one layer of cells does — at the farthest depth's
step, the finest.
"""

from __future__ import annotations

import numbers

import numpy as np

from rbpose.common.roi import search_grid
from rbpose.filter_worker.params import FilterParams

__all__ = ["candidates_around", "find_cells", "search_candidates"]


def search_candidates(width: int, height: int, params: FilterParams, crop_side_px, on_surface: bool
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The candidates of a search of a ``width`` × ``height`` px image: ``(uvz (C, 3), half_widths (C, 3))``
    (:func:`rbpose.common.roi.search_grid`); ``crop_side_px(z)`` the crop side (px) at depths ``z`` (m, array);
    ``on_surface``: one layer of cells, at the farthest search depth. Raises ValueError for a bad image size."""
    integral = isinstance(width, numbers.Integral) and isinstance(height, numbers.Integral)
    if not integral or min(width, height) < 1:
        raise ValueError(f"image size must be positive integers, got {width!r} × {height!r}")
    depths = np.sort(np.asarray(params.search_depths_m, dtype=np.float64))
    if on_surface:
        depths = depths[-1:]
    return search_grid(int(width), int(height), depths, crop_side_px(depths), params.search_stride,
                       params.search_max_rois)


def find_cells(find_uvz: np.ndarray, uvz: np.ndarray, best: np.ndarray, crop_side_px, k: int, floor: float
               ) -> np.ndarray:
    """The centres (m ≤ k, 3) (u px, v px, z m) a search's find is refined around on the next frame
    (docs/algorithm.md §11.3): the find itself ``find_uvz`` (3,) (its particles' mean), then the best other grid
    cells — candidates ``uvz`` (C, 3) of best similarity ``best`` (C,) at least ``floor`` — whose image centre is
    farther than the crop side (``crop_side_px(z)``) from every centre kept. A lookalike can top the coarse grid
    while the object, a cell or two behind it, scores higher once its crop is centred and scaled."""
    centres = [np.asarray(find_uvz, dtype=np.float64)]
    if k <= 1:
        return np.array(centres)
    for i in np.argsort(-np.asarray(best), kind="stable"):
        if best[i] < floor or len(centres) >= k:
            break
        near = [np.hypot(*(uvz[i, :2] - c[:2])) <= min(crop_side_px(uvz[i, 2]), crop_side_px(c[2])) for c in centres]
        if not any(near):
            centres.append(np.asarray(uvz[i], dtype=np.float64))
    return np.array(centres)


def candidates_around(centres: np.ndarray, uv_spread_px: np.ndarray, depth_spread: float, n: int,
                      params: FilterParams, rng: np.random.Generator) -> np.ndarray:
    """``n`` candidates (n, 3) shared out over ``centres`` (m, 3) (the first takes the remainder): (u, v) ±
    U(``uv_spread_px`` (m,)) and z · U(1 ± ``depth_spread``), clipped to the filter's depth range."""
    centres = np.atleast_2d(np.asarray(centres, dtype=np.float64))
    m = centres.shape[0]
    counts = np.full(m, n // m)
    counts[0] += n - counts.sum()
    at, spread = np.repeat(centres, counts, axis=0), np.repeat(np.asarray(uv_spread_px, np.float64).reshape(m), counts)
    uvz = np.empty((n, 3))
    uvz[:, 0] = at[:, 0] + rng.uniform(-spread, spread, n)
    uvz[:, 1] = at[:, 1] + rng.uniform(-spread, spread, n)
    uvz[:, 2] = np.clip(at[:, 2] * rng.uniform(1 - depth_spread, 1 + depth_spread, n), params.min_depth_m,
                        params.max_depth_m)
    return uvz
