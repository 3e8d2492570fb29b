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

__all__ = ["REFINE_STEP", "candidates_around", "pattern_around", "refine_cells", "refinement_candidates",
           "search_candidates"]

# The refinement pattern's step (fraction of the crop side): the encoder's similarity at the true pose falls from
# ~0.95 to ~0.85 at 0.05 of a crop side off and to ~0.7 at 0.1 (measured on the hard-scene caches, session 21), so
# points 0.1 apart leave any object inside a cell within 0.05 of one of them.
REFINE_STEP = 0.1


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


def refine_cells(uvz: np.ndarray, best: np.ndarray, crop_side_px, k: int, depth_sep: float) -> np.ndarray:
    """Indices (m ≤ k,) of the grid cells a search's find is refined around on the next frame (docs/algorithm.md
    §11.3), best first: candidates ``uvz`` (C, 3) (u px, v px, z m) of best similarity ``best`` (C,), each kept
    unless a kept cell is both nearer in the image than half the smaller crop side (``crop_side_px(z)``) and
    within ``depth_sep`` in log-depth of it. Cells the rejection memory hid (similarity -1) are never kept.

    Why depth counts: a grid cell is off by up to half a step in centre and scale, and the encoder's similarity
    falls from ~0.95 to ~0.6 over a tenth of a crop side or ~15 % of scale (measured on the hard scenes, session
    21), so the cell on the object often ranks below a lookalike, or below a zoomed-in view of the object itself
    at another depth of the same place; suppressing by image position alone dropped the cell at the right depth."""
    best = np.asarray(best, dtype=np.float64)
    log_z, sides, kept = np.log(uvz[:, 2]), np.asarray(crop_side_px(uvz[:, 2]), np.float64), []
    for i in np.argsort(-best, kind="stable"):
        if len(kept) >= k or best[i] <= -1.0:
            break
        near = [np.hypot(*(uvz[i, :2] - uvz[j, :2])) <= 0.5 * min(sides[i], sides[j])
                and abs(log_z[i] - log_z[j]) <= depth_sep for j in kept]
        if not any(near):
            kept.append(int(i))
    return np.array(kept, dtype=np.int64)


def pattern_around(cells: np.ndarray, sides_px: np.ndarray, depth_half: np.ndarray, step: float, n_depths: int
                   ) -> np.ndarray:
    """Candidates (m · 9 · n_depths, 3) on a regular pattern around each of ``cells`` (m, 3) (u px, v px, z m):
    u and v at -1, 0, +1 × ``step`` × the cell's crop side ``sides_px`` (m,), crossed with ``n_depths`` (1 or 3)
    depths z · (1 + d · 2/3 · ``depth_half`` (m,)), d in (-1, 0, 1) (one depth: the cell's). With ``step`` 0.1 and
    the grid's half-gap in depth, a cell's best pattern point is within 0.05 of a crop side and ~7 % of scale of
    any object inside the cell."""
    if n_depths not in (1, 3):
        raise ValueError(f"n_depths must be 1 or 3, got {n_depths!r}")
    cells = np.atleast_2d(np.asarray(cells, dtype=np.float64))
    d = np.array([-1.0, 0.0, 1.0]) if n_depths == 3 else np.zeros(1)
    a, b, c = np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], d, indexing="ij")
    offs = np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1)  # (9 · n_depths, 3)
    s = np.asarray(sides_px, np.float64).reshape(-1, 1) * step
    h = np.asarray(depth_half, np.float64).reshape(-1, 1) * (2.0 / 3.0)
    out = np.empty((cells.shape[0], offs.shape[0], 3))
    out[..., 0] = cells[:, :1] + offs[:, 0] * s
    out[..., 1] = cells[:, 1:2] + offs[:, 1] * s
    out[..., 2] = cells[:, 2:3] * (1.0 + offs[:, 2] * h)
    return out.reshape(-1, 3)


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


def refinement_candidates(uvz: np.ndarray, jitter: np.ndarray, best: np.ndarray, find_uvz: np.ndarray, crop_side_px,
                          params: FilterParams, on_surface: bool, rng: np.random.Generator) -> np.ndarray:
    """The ``n_init`` candidates (n_init, 3) a search's find is refined on, the next frame (docs/algorithm.md
    §11.3): a regular pattern (:func:`pattern_around`) around each of the ``search_refine_cells`` best distinct
    grid cells (:func:`refine_cells`), the rest drawn around the find ``find_uvz`` (3,) (its particles' mean;
    :func:`candidates_around`, ± ``search_refine_frac`` of the crop side, × U(1 ± ``box_depth_spread``)).
    ``uvz`` (C, 3), ``jitter`` (C, 3) and ``best`` (C,): the scored grid, its half-widths and best similarities;
    ``on_surface``: the search ran on the observed surface (one depth per pattern)."""
    p, n_depths = params, 1 if on_surface else 3
    k = min(p.search_refine_cells, p.n_init // (9 * n_depths)) if p.search_refine_cells > 1 else 0
    parts = []
    if k > 0:
        gaps = np.diff(np.log(np.sort(np.asarray(p.search_depths_m, np.float64))))
        idx = refine_cells(uvz, best, crop_side_px, k, 0.5 * gaps.min() if gaps.size else 0.1)
        cells = uvz[idx]
        parts.append(pattern_around(cells, crop_side_px(cells[:, 2]), jitter[idx, 2] / cells[:, 2], REFINE_STEP,
                                    n_depths))
    rest = p.n_init - sum(len(q) for q in parts)
    if rest > 0:
        c = np.asarray(find_uvz, dtype=np.float64)[None]
        parts.append(candidates_around(c, p.search_refine_frac * crop_side_px(c[:, 2]), p.box_depth_spread, rest, p,
                                       rng))
    return np.concatenate(parts)
