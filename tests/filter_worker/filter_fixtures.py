"""Shared helpers for the filter-core tests: a grid codebook, a camera and a moving synthetic object."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from rbpose.common.geometry import axis_angle_to_matrix, pose_matrix, random_rotations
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
