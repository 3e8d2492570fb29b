"""The memory of lookalikes a global search found and probation rejected (docs/algorithm.md §11.6).

A rejected find's image region (one crop side around its centre: lookalikes are textured regions, and finds on one
came 30–70 px apart, measured), within :data:`DEPTH_BAND` of its depth, is hidden from the next
:data:`HIDE_SEARCHES` searches, twice
as many each time the same region is rejected again (a static lookalike), at most :data:`HIDE_MAX_SEARCHES`;
at most :data:`MEMORY` regions are remembered per track. Pure numpy, no I/O.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .replies import Scores

__all__ = ["DEPTH_BAND", "HIDE_MAX_SEARCHES", "HIDE_SEARCHES", "MEMORY", "LookalikeMemory", "RejectedRegion"]

HIDE_SEARCHES = 10  # a rejected find's region is hidden from this many global searches,
HIDE_MAX_SEARCHES = 80  # doubled each time the same region is rejected again, up to this
MEMORY = 16  # rejected regions remembered per track
# |log(z / z_find)| within which a candidate is the rejected find's region: less than the gap between two search
# depths (log 1.45 = 0.37), so the same place at another grid depth stays searchable. A find is often a zoomed-in
# or zoomed-out view of the object itself (docs/algorithm.md §11.3); hidden at every depth, its rejection hid the
# object. Measured (session 21): hard scenes development 62.29 / 70.93 -> 64.11 / 72.73, held-out 51.51 / 59.31 ->
# 51.08 / 59.30.
DEPTH_BAND = 0.3

CropSide = Callable[[np.ndarray | float], np.ndarray | float]
"""Crop side (px) at depth z (m), scalar or array (:func:`rbpose.common.roi.crop_side_px` of the track)."""


@dataclass
class RejectedRegion:
    """A rejected find: ``centre`` (u px, v px, z m), searches it is still hidden from, times it was rejected."""

    centre: np.ndarray
    searches_left: int
    rejections: int = 1


@dataclass
class LookalikeMemory:
    """Rejected regions of one track (module docstring); ``crop_side`` gives the region size at a depth."""

    crop_side: CropSide
    regions: list[RejectedRegion] = field(default_factory=list)

    def near(self, uvz: np.ndarray, spot: np.ndarray) -> np.ndarray:
        """(C,) whether candidates ``uvz`` (C, 3) look at the same patch as ``spot`` (u, v, z) at about its depth:
        centres closer than the smaller of the two crops' sides, depths within :data:`DEPTH_BAND` in log."""
        limit = np.minimum(self.crop_side(uvz[:, 2]), self.crop_side(spot[2]))
        same_depth = np.abs(np.log(uvz[:, 2] / spot[2])) < DEPTH_BAND
        return (np.hypot(uvz[:, 0] - spot[0], uvz[:, 1] - spot[1]) < limit) & same_depth

    def reject(self, spot: np.ndarray) -> None:
        """Remember a rejected find at ``spot`` (u, v, z)."""
        for region in self.regions:
            if self.near(spot[None, :], region.centre)[0]:
                region.centre, region.rejections = spot, region.rejections + 1
                region.searches_left = min(HIDE_MAX_SEARCHES, HIDE_SEARCHES * 2 ** (region.rejections - 1))
                return
        self.regions.append(RejectedRegion(spot, HIDE_SEARCHES))
        del self.regions[:-MEMORY]

    def hidden(self, uvz: np.ndarray) -> np.ndarray:
        """(C,) which search candidates ``uvz`` (C, 3) are hidden; each call is one search and uses up one of
        every region's hidden searches (the object itself may move there)."""
        hide = np.zeros(uvz.shape[0], dtype=bool)
        for region in self.regions:
            if region.searches_left > 0:
                hide |= self.near(uvz, region.centre)
                region.searches_left -= 1
        return hide

    def suppressed(self, uvz: np.ndarray, scores: Scores) -> Scores:
        """``scores`` of search candidates ``uvz`` (C, 3) with the hidden ones (:meth:`hidden`) set to
        similarity -1 (one search used up)."""
        hide = self.hidden(uvz)
        if not hide.any():
            return scores
        best, top_sims, sims = scores.best.copy(), scores.top_sims.copy(), scores.support_sims.copy()
        best[hide] = -1.0
        top_sims[hide] = -1.0
        sims[hide] = -1.0
        s_max = max(float(best.max()), float(top_sims.max()) if top_sims.size else -1.0)
        # everything else (depth scores, scored translations) as it came
        return dataclasses.replace(scores, support_sims=sims, top_sims=top_sims, best=best, s_max=s_max)

    def clear(self) -> None:
        self.regions = []
