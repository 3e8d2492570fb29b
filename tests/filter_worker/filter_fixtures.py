"""Shared helpers for the filter-core tests: a grid codebook, a camera and a moving synthetic object."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix, project_points, random_rotations
from rbpose.filter_worker.rbpf import RBPFTracker, ScoringPlan
from rbpose.filter_worker.rotation import RotationGraph
from rbpose.filter_worker.synthetic import SimilarityScores, SyntheticSimilarity, synthetic_codebook

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 640, 480
DT = 1.0 / 30.0


@lru_cache(maxsize=4)
def grid_codebook(spacing_deg: float = 15.0, k: int = 12):
    """The project's near-uniform grid (15° → 4,392 rotations) with kNN lists."""
    return synthetic_codebook(spacing_deg, k)


@lru_cache(maxsize=4)
def grid_graph(spacing_deg: float = 15.0) -> RotationGraph:
    return RotationGraph.from_codebook(grid_codebook(spacing_deg))


def box_around(T: np.ndarray, offset_px=(12.0, -8.0), scale: float = 1.1) -> tuple[float, float, float, float]:
    """A square 2D box (x, y, w, h) px around the grid codebook's object at pose ``T`` (4, 4), its centre moved
    by ``offset_px`` and its side scaled by ``scale`` (1.0: the codebook's crop side at that depth)."""
    cb = grid_codebook()
    side = cb.crop_side_px * cb.d_render_m / T[2, 3] * K[0, 0] / cb.f_ref_px * scale
    u, v = project_points(T[:3, 3], K) + np.asarray(offset_px)
    return float(u - side / 2), float(v - side / 2), float(side), float(side)


class MovingObject:
    """A true pose that translates and rotates smoothly (a few px and ~1.3° per frame)."""

    def __init__(self, seed: int = 0, t0=(0.05, -0.03, 0.8), v=(0.002, 0.001, 0.002), w=(0.0, 0.02, 0.01)):
        self.R0 = random_rotations(1, np.random.default_rng(seed))[0]
        self.t0, self.v, self.w = np.asarray(t0), np.asarray(v), np.asarray(w)

    def pose(self, k: int) -> np.ndarray:
        return pose_matrix(axis_angle_to_matrix(self.w * k) @ self.R0, self.t0 + self.v * k)


def score(model: SyntheticSimilarity, plan: ScoringPlan, T: np.ndarray | None, rng) -> SimilarityScores:
    return model.score(plan.translations, plan.support, T, rng, plan.top_k)


def step(tracker: RBPFTracker, model: SyntheticSimilarity, T: np.ndarray | None, rng, frame: int,
         dt: float = DT):
    """One frame of the loop a service runs: plan, score (synthetic), update; returns the estimate (a lost
    track's frame is only predicted)."""
    plan = tracker.plan(dt, frame)
    if plan is not None:
        tracker.update(score(model, plan, T, rng), frame)
    return tracker.estimate()
