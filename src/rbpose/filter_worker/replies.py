"""Checking a scoring reply against the plan it answers, in one place, before anything in a track changes.

:class:`FrameOrder` keeps the frame ids of a track's streams in order (duplicates and older ids refused,
counted). A reply (docs/CONTRACTS.md "Scoring result") has ``support_sims`` (N, S), ``top_idx`` (N, k), ``top_sims``
(N, k) and ``best`` (N,). :func:`checked_scores` returns them as :class:`Scores` or raises :class:`ScoreError`
naming what is wrong (NaN/inf, wrong shape or dtype, empty, out of range). NaNs inside the support similarities
are caught later through the likelihood sums, which cost nothing extra.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .likelihood import SIMILARITY_LIMIT

__all__ = ["FrameOrder", "ScoreError", "Scores", "checked_scores"]


class ScoreError(ValueError):
    """A scoring result that cannot be used (NaN/inf, wrong shape, empty, out of range)."""


class _Plan(Protocol):
    translations: np.ndarray
    support: np.ndarray | None
    kind: str


@dataclass
class Scores:
    """A checked reply: ``support_sims`` (N, S) (or (N, 0) for a top-k-only full-codebook reply), ``top_idx``
    (N, k) int64, ``top_sims`` (N, k), ``best`` (N,), and ``s_max`` the largest similarity anywhere in it."""

    support_sims: np.ndarray
    top_idx: np.ndarray
    top_sims: np.ndarray
    best: np.ndarray
    s_max: float = field(default=0.0)
    depth: np.ndarray | None = None  # (N,) depth scores in [0, 1], -1: no reading (docs/algorithm.md §18)
    translations: np.ndarray | None = None  # (N, 3) m: where the worker scored the plan's, moved (§18.5)


def checked_scores(result: object, plan: _Plan, n_rotations: int) -> Scores:
    """The reply ``result`` to ``plan`` after shape / dtype / range checks (codebook of ``n_rotations``)."""
    arrays = {}
    for name in ("support_sims", "top_idx", "top_sims", "best"):
        a = getattr(result, name, None)
        if a is None:
            raise ScoreError(f"score result has no {name!r}")
        arrays[name] = np.asarray(a)
    sims, top_idx = arrays["support_sims"], arrays["top_idx"]
    top_sims, best = arrays["top_sims"], arrays["best"]
    n = plan.translations.shape[0]
    s = n_rotations if plan.support is None else plan.support.shape[0]
    # A full-codebook plan may be answered with the global top-k alone (support_sims (N, 0)); any other plan
    # needs its support's similarities.
    topk_only = plan.support is None and sims.ndim == 2 and sims.shape == (n, 0) and top_idx.size > 0
    if (sims.size == 0 and not topk_only) or best.size == 0:
        raise ScoreError(f"empty scores: support_sims {sims.shape}, best {best.shape}; expected ({n}, {s})")
    if sims.shape != (n, s) and not topk_only:
        raise ScoreError(f"support_sims has shape {sims.shape}, the {plan.kind} plan expects (N={n}, S={s})")
    if not np.issubdtype(sims.dtype, np.floating):
        raise ScoreError(f"support_sims must be floating point, got {sims.dtype}")
    if best.shape != (n,):
        raise ScoreError(f"best has shape {best.shape}, expected ({n},)")
    if top_idx.ndim != 2 or top_idx.shape[0] != n or top_sims.shape != top_idx.shape:
        raise ScoreError(f"top_idx {top_idx.shape} / top_sims {top_sims.shape} must both be (N={n}, k)")
    if top_idx.size and not np.issubdtype(top_idx.dtype, np.integer):
        raise ScoreError(f"top_idx must be integer codebook indices, got {top_idx.dtype}")
    if top_idx.size and (top_idx.min() < 0 or top_idx.max() >= n_rotations):
        raise ScoreError(f"top_idx outside the codebook [0, {n_rotations})")
    for name, a in (("best", best), ("top_sims", top_sims)):
        a64 = a.astype(np.float64)
        if not np.isfinite(a64).all():
            raise ScoreError(f"{name} contains NaN/inf")
        if (np.abs(a64) > SIMILARITY_LIMIT).any():
            raise ScoreError(f"{name} has similarities outside [-1, 1]")
    s_max = float(best.max())
    if top_sims.size:
        s_max = max(s_max, float(top_sims.max()))
    depth = getattr(result, "depth_scores", None)
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != (n,):
            raise ScoreError(f"depth_scores has shape {depth.shape}, expected ({n},)")
        if not np.isfinite(depth).all() or (depth > 1.0).any() or ((depth < 0) & (depth != -1.0)).any():
            raise ScoreError("depth_scores must lie in [0, 1] (or be -1: no reading)")
    moved = getattr(result, "translations", None)
    if moved is not None:
        moved = np.asarray(moved, dtype=np.float64)
        if moved.shape != (n, 3):
            raise ScoreError(f"translations has shape {moved.shape}, expected ({n}, 3)")
        if not np.isfinite(moved).all() or (moved[:, 2] <= 0).any():
            raise ScoreError("translations must be finite, with depth z > 0")
    return Scores(sims, top_idx.astype(np.int64, copy=False), top_sims, best, s_max, depth, moved)


class FrameOrder:
    """The last frame id of each stream of a track ("track" frames, "search" frames): a duplicate or older id is
    refused and counted in ``counters`` (``duplicate_frames``, ``older_frames``); calls without ids always pass."""

    def __init__(self, counters: dict[str, int]) -> None:
        self.counters = counters
        self.last: dict[str, int] = {}

    def newer(self, frame_id: int | None, stream: str) -> bool:
        """Whether ``frame_id`` is newer than the last id of ``stream`` (and remember it if so)."""
        if frame_id is None:
            return True
        last = self.last.get(stream)
        if last is not None and frame_id == last:
            self.counters["duplicate_frames"] += 1
            return False
        if last is not None and frame_id < last:
            self.counters["older_frames"] += 1
            return False
        self.last[stream] = int(frame_id)
        return True
