"""Region-based refinement where the pixels are (docs/algorithm.md §15.3).

A score request may carry ``refine_from``: the worker refines that pose on the request's frame with the
object's :class:`~rbpose.region.refiner.RegionRefiner` and returns it with the scores. The refiner needs the
frame, which only the worker holds (sending frames to every filter would cost 27 MB/s per VGA camera across
hosts); the filter decides what the refined pose means.

Viewpoint models are loaded from the cache on first use; one that was never built is built once in a
background thread (about 25 s per object on a CPU), and requests are answered without refinement meanwhile.
Each track's colour histograms are kept between its frames (the refiner's only state), at most
``max_tracks`` of them.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np

from rbpose.region.refiner import ColourHistograms, RefineResult, RegionRefiner

from .on_demand import BuiltOnDemand

log = logging.getLogger("rbpose.gpu_worker.refine")

__all__ = ["RefinementService"]


class RefinementService:
    """Refiners of the objects of ``folders`` ({object name: model folder}), loaded or built on demand."""

    def __init__(self, folders: dict[str, str | os.PathLike], max_tracks: int = 512, build: bool = True) -> None:
        from rbpose.region.viewpoints import ViewpointModel, ensure_viewpoint_model, viewpoint_location

        self.folders = {k: Path(v) for k, v in folders.items()}
        self.max_tracks = max_tracks
        self._refiners: BuiltOnDemand[RegionRefiner] = BuiltOnDemand(
            self.folders,
            lambda name: RegionRefiner(ViewpointModel.load(viewpoint_location(self.folders[name]))),
            lambda name: RegionRefiner(ensure_viewpoint_model(self.folders[name], progress=False)),
            "viewpoint model (region-based refinement)", log, build_missing=build)
        self._histograms: OrderedDict[str, ColourHistograms] = OrderedDict()
        self.counters = {"refined": 0, "unavailable": 0, "failed": 0}

    def refiner(self, name: str) -> RegionRefiner | None:
        """The object's refiner, or None while its viewpoint model is missing (a build is then started)."""
        return self._refiners.get(name)

    def refine(self, track: str, name: str, image, K: np.ndarray, T0: np.ndarray) -> tuple[RefineResult | None, bool]:
        """Refine ``T0`` (4, 4) of ``track``'s object ``name`` on ``image`` (H, W, 3) uint8 (numpy or a
        tensor): (the result or None, whether the object has a refiner). None with True: the refinement did not
        converge or failed (logged, counted); None with False: no refiner (yet)."""
        ref = self.refiner(name)
        if ref is None:
            self.counters["unavailable"] += 1
            return None, False
        if not isinstance(image, np.ndarray):
            image = image.detach().cpu().numpy()
        try:
            res = ref.refine(image, K, T0, self._histograms.get(track))
        except (ValueError, np.linalg.LinAlgError) as exc:
            self.counters["failed"] += 1
            log.debug("track %s: refinement failed: %s", track, exc)
            return None, True
        if res.histograms is not None:
            self._histograms[track] = res.histograms
            self._histograms.move_to_end(track)
            while len(self._histograms) > self.max_tracks:
                self._histograms.popitem(last=False)
        self.counters["refined"] += 1
        return (res if res.converged else None), True
