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

__all__ = ["search_candidates"]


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
