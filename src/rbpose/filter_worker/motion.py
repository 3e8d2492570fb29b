"""Motion models: translation in (u, v, z) and the rotation diffusion (docs/algorithm.md §7).

A particle's translation is parametrised as its image centre (u, v) in pixels and depth z in metres. The
noise figures of :class:`~rbpose.filter_worker.params.FilterParams` (σ_uv, σ_z) are per reference frame
interval dt_ref; frames can be skipped or arrive at another rate, so every prediction takes the real
interval dt:

- ``random_walk``: ``uvz += N(0, diag(σ_uv, σ_uv, σ_z)²) · sqrt(dt / dt_ref)`` (a Wiener process: the
  variance grows linearly with time).
- ``constant_velocity`` (damped): ``uvz += α · v̄ · (dt / dt_ref) + noise`` with the same noise scaling, where
  ``v̄`` is the track's mean displacement per reference interval estimated from consecutive estimates
  (:func:`velocity_from_means`) and α the damping; with ``speed_noise`` k > 0 each axis's noise std grows with
  the displacement the velocity predicts, ``σ' = hypot(σ, k · |v̄| · dt / dt_ref)`` (a fast track's next step
  is less certain than a slow one's).

Depth is clipped to ``[min_depth_m, max_depth_m]`` so no particle ever sits behind the camera. Rotations
diffuse on the codebook graph, linearly in time (:func:`diffusion_schedule`, :func:`diffused_rotations`).
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.rotation import RotationGraph, RotationPosterior

__all__ = ["interval_ratio", "motion_noise_std", "predict_uvz", "velocity_from_means"]


def interval_ratio(dt: float, params: FilterParams) -> float:
    """``dt / dt_ref`` after checking ``dt`` (s) is a finite positive interval."""
    if not isinstance(dt, numbers.Real) or isinstance(dt, bool) or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"frame interval dt must be a finite positive number of seconds, got {dt!r}")
    return float(dt) / params.frame_interval_s


def motion_noise_std(dt: float, params: FilterParams, inflation: float = 1.0) -> np.ndarray:
    """Per-axis noise std (3,) = (σ_u px, σ_v px, σ_z m) for an interval ``dt`` (s), times ``inflation``."""
    scale = math.sqrt(interval_ratio(dt, params)) * inflation
    return np.array([params.sigma_uv_px, params.sigma_uv_px, params.sigma_z_m]) * scale


def predict_uvz(
    uvz: np.ndarray,
    dt: float,
    params: FilterParams,
    rng: np.random.Generator,
    velocity: np.ndarray | None = None,
    inflation: float = 1.0,
) -> np.ndarray:
    """Predicted particles (N, 3) (u px, v px, z m) after an interval ``dt`` (s).

    ``velocity`` (3,) is the track's displacement per reference interval (used by ``constant_velocity``
    only; None means at rest); ``inflation`` multiplies the noise (a lost track searches wider).
    """
    uvz = np.asarray(uvz, dtype=np.float64)
    if uvz.ndim != 2 or uvz.shape[1] != 3:
        raise ValueError(f"uvz must be (N, 3), got {uvz.shape}")
    ratio = interval_ratio(dt, params)
    std = motion_noise_std(dt, params, inflation)
    moving = params.motion_model == "constant_velocity" and velocity is not None
    if moving and params.speed_noise > 0:  # the faster the track, the less its velocity says of the next step
        std = np.hypot(std, params.speed_noise * ratio * np.abs(np.asarray(velocity, dtype=np.float64)))
    out = uvz + rng.standard_normal(uvz.shape) * std
    if moving:
        out += params.velocity_damping * ratio * np.asarray(velocity, dtype=np.float64)
    np.clip(out[:, 2], params.min_depth_m, params.max_depth_m, out=out[:, 2])
    return out


def velocity_from_means(
    previous: np.ndarray, current: np.ndarray, elapsed_s: float, params: FilterParams
) -> np.ndarray:
    """Mean displacement (3,) per reference interval between two estimates (u, v, z) ``elapsed_s`` apart."""
    ratio = interval_ratio(elapsed_s, params)
    return (np.asarray(current, dtype=np.float64) - np.asarray(previous, dtype=np.float64)) / ratio


def diffusion_schedule(ratio: float, p: FilterParams) -> tuple[int, float]:
    """(steps, lazy fraction per step) of the rotation diffusion over ``ratio`` reference intervals.

    The diffusion is a Wiener process on the codebook graph: its variance grows linearly in time, one full
    step of the σ_ref kernel (``rotation_diffusion_deg``) per reference interval, whatever the frame rate.
    An interval is ``steps = ceil(ratio)`` lazy steps of fraction ``min(1, ratio / steps)`` each
    (:meth:`RotationGraph.diffusion_operator`: a lazy step's variance is exactly that fraction of a full
    step's), so 60 fps gets two half steps where 30 fps gets one full step, and a 1.05 interval of a 30 fps
    camera 2 × 0.525 — variance ∝ dt, per second independent of the frame rate. An interval within 0.1 % of
    a whole number of reference intervals takes that many full steps (nanosecond stamps at 30 fps are
    33333333 or 33333334 ns apart: one step each, not two half steps). Long gaps are capped at
    ``max_diffusion_steps`` full steps. (Narrowing σ instead was not linear: on the 10° grid
    half the variance per step realised 0.36 of a full step, a quarter 0.07, so 60 fps got 73 % and 120 fps
    29 % of the intended diffusion per second.)
    """
    if p.rotation_diffusion_deg <= 0:
        return 0, 0.0
    steps = int(min(p.max_diffusion_steps, max(1, math.ceil(ratio - 1e-3))))
    return steps, min(1.0, ratio / steps)


def diffused_rotations(
    graph: RotationGraph, rotations: RotationPosterior, weights: np.ndarray, dt: float, p: FilterParams
) -> tuple[RotationPosterior, int]:
    """The rotation posteriors diffused over ``dt`` s (docs/algorithm.md §7, :func:`diffusion_schedule`), and
    how many times the support was cut back to ``support_max_size`` first: frames without a measurement (stale,
    lost) and long gaps would dilate it step after step until it is the whole codebook (≈ 20 ms per frame at
    M = 15,000, several times that on a loaded CPU). ``weights`` (N,): the particles' normalised weights."""
    steps, fraction = diffusion_schedule(interval_ratio(dt, p), p)
    sigma = math.radians(p.rotation_diffusion_deg)
    cuts = 0
    for _ in range(steps):
        if rotations.size > p.support_max_size:
            rotations = rotations.pruned(weights, p.support_max_size, p.support_min_mass)
            cuts += 1
        rotations = graph.diffuse(rotations, sigma, 1, fraction)
    return rotations, cuts
