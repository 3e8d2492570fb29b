"""Fusing the region-based refinement with the particle filter (docs/algorithm.md §15.4). Pure; no bus.

Each track keeps a *refined chain*: the last refined pose the filter agreed with. The next score request asks
the worker to refine that pose (or, with no chain, the filter's own estimate) on the new frame. When the reply
comes, the refined pose is accepted only if it agrees with the filter's posterior — translation within
``refine_gate_d`` object diameters of the particles' mean, rotation within ``refine_gate_deg`` of the
posterior's dominant mode (modulo the object's symmetry: ``rbpose.common.symmetry``) — and its contour was found
along at least ``refine_min_contour`` of its lines. An accepted pose

* is the pose the track reports for that frame (the filter's rotation lives on a 10° grid; the refiner's does
  not), and
* re-centres the ``refine_recentre`` share of the particles with the lowest weights on its translation, so
  the filter's translation follows the precise one without losing its spread.

A refined pose that disagrees breaks the chain (the next frame refines the filter's estimate again) and is
counted — unless ``refine_hold_frames`` > 0: a chain the filter agreed with is then *held* for up to that many
frames in a row while its contour is still found (the filter sliding off under an occluder, or switching to the
flip of a near-symmetric view, while the refiner stays on the object): its pose is published, not `ok`.

With depth the two measure different things well: across the line of sight the contour places the object to
within a millimetre, along it the refiner (which sees only the silhouette's scale) is off by 5–7 mm (median;
p90 11–19 mm) while the depth term holds the filter's range. With ``refine_range_from_depth`` (and a frame whose
update weighed depth) the refined pose the chain keeps (agreed or held) is moved along its ray to the filter's
range: the contour's direction and rotation, the depth's range. The gates judge it as refined, so a disagreement
in range still breaks the chain (docs/algorithm.md §18.5).

The filter and the refiner disagreeing is the signal that one of them is wrong: a frame whose refined
pose was rejected (or did not converge) is not published `ok` (:meth:`RefinedChain.contradicts`; measured on
the hard-scene benchmark, docs/algorithm.md §15.4); nor is one whose agreed refined pose found its contour
along fewer than ``refine_ok_contour`` of its lines (the image does not confirm the outline: a lookalike, a
slide, a wrong rotation of a plain object); nor, after a global search's find, any frame before the filter first
agrees with a refined pose of it (:meth:`RefinedChain.await_agreement`: a lookalike can score above the object
itself, and a track that never had a confident level has no probation to catch it). A worker without the
object's viewpoint model refines nothing and contradicts nothing. The refined pose never revives a lost track.

A published refined pose carries the contour fit's translation covariance (:func:`refined_covariance`,
docs/algorithm.md §15.5), and is not `ok` when that covariance leaves its range vaguer than
``ok_max_range_sigma_d`` diameters (:func:`too_uncertain`): :func:`published_refined` is what the scheduler
publishes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rbpose.common.geometry import matrix_to_quaternion, translation_to_uvz
from rbpose.common.symmetry import symmetric_angle_deg
from rbpose.filter_worker.params import FilterParams
from rbpose.filter_worker.particles import TranslationParticles

__all__ = ["RefinedChain", "recentred"]


@dataclass
class RefinedChain:
    """One track's refined-pose chain and its counts (``agreed``, ``disagreed``, ``held``, ``unrefined``)."""

    pose: np.ndarray | None = None  # the chain's refined T_cam_obj (4, 4), mesh origin
    accepted_frame: int | None = None  # the frame ``pose`` belongs to (agreed or held)
    agreed_frame: int | None = None  # the last frame whose refined pose the filter agreed with
    rejected_frame: int | None = None  # the last frame whose refined pose was rejected or did not converge
    weak_frame: int | None = None  # the last frame agreed with a contour below refine_ok_contour
    held: int = 0  # frames in a row the chain has been held against the filter
    awaiting: bool = False  # a search find: no frame is `ok` until a refined pose of it is agreed (or none can be)
    counts: dict[str, int] = field(default_factory=lambda: {"agreed": 0, "disagreed": 0, "held": 0, "unrefined": 0})

    def start_pose(self, estimate_T: Callable[[], np.ndarray]) -> np.ndarray:
        """The pose the next request asks to refine (4, 4): the chain's, else the filter's estimate, asked of
        ``estimate_T`` only then (an estimate costs ~1 ms of the filter's time per frame)."""
        return np.array(self.pose if self.pose is not None else estimate_T(), dtype=np.float64)

    def reset(self) -> None:
        self.pose, self.accepted_frame, self.held = None, None, 0

    def await_agreement(self) -> None:
        """A global search found the track again (or for the first time): its similarity alone confirms nothing
        — a lookalike can score above the object itself — so no frame is `ok` until the filter agrees with a
        refined pose (module docstring)."""
        self.reset()
        self.awaiting = True

    def fuse(self, refined: np.ndarray | None, contour: float, frame_id: int, estimate, params: FilterParams,
             diameter_m: float, symmetry: dict | None, center: np.ndarray, available: bool = True,
             measured_depth: bool = False) -> bool:
        """Accept or reject the worker's ``refined`` pose (4, 4) of ``frame_id`` against the filter's
        ``estimate`` (a :class:`~rbpose.filter_worker.rbpf.TrackEstimate` after the update); ``center`` (3,) the
        codebook's reference point (object frame, m), where the translations are compared; ``available``: the
        worker could refine (False: no refined pose, and no contradiction); ``measured_depth``: the update
        weighed the frame's depth — with ``refine_range_from_depth`` the pose kept (agreed or held) is moved along
        its ray to the filter's range, after the gates (module docstring). True if accepted."""
        if refined is None:
            self.counts["unrefined"] += 1
            self.reset()
            if available:
                self.rejected_frame = frame_id
            else:
                self.awaiting = False  # the worker cannot refine this object: no second opinion to wait for
            return False
        gate_t = params.refine_gate_d * diameter_m
        c_ref = refined[:3, :3] @ center + refined[:3, 3]
        c_est = estimate.T_cam_obj[:3, :3] @ center + estimate.translation
        near = np.linalg.norm(c_ref - c_est) <= gate_t  # gated as refined: a disagreement in range counts too
        if measured_depth and params.refine_range_from_depth:
            refined = np.array(refined, dtype=np.float64)
            refined[:3, 3] = c_ref * (np.linalg.norm(c_est) / np.linalg.norm(c_ref)) - refined[:3, :3] @ center
        # the dominant mode only: a minor mode is often the flip of a near-symmetric view, and a refined pose
        # accepted there was followed 180° off (measured: plain hard scene, mustard bottle seen from the side)
        turned = float(symmetric_angle_deg(refined[:3, :3], estimate.T_cam_obj[:3, :3], symmetry))
        if near and turned <= params.refine_gate_deg and contour >= params.refine_min_contour:
            self.pose, self.accepted_frame = np.array(refined, dtype=np.float64), frame_id
            self.agreed_frame, self.held, self.awaiting = frame_id, 0, False
            self.counts["agreed"] += 1
            if params.refine_ok_contour is not None and contour < params.refine_ok_contour:
                self.weak_frame = frame_id
            return True
        self.rejected_frame = frame_id
        if self.pose is not None and self.held < params.refine_hold_frames and contour >= params.refine_min_contour:
            # the filter moved away from a chain it agreed with: hold the chain (its pose is published, `stale`)
            self.pose, self.accepted_frame = np.array(refined, dtype=np.float64), frame_id
            self.held += 1
            self.counts["held"] += 1
            return False
        self.counts["disagreed"] += 1
        self.reset()
        return False

    def pose_for(self, frame_id: int) -> np.ndarray | None:
        """The refined pose published for ``frame_id`` (agreed, or held against the filter), or None."""
        return self.pose if self.accepted_frame == frame_id else None

    def agreed_on(self, frame_id: int) -> bool:
        """Whether the filter agreed with the refined pose of ``frame_id``."""
        return self.agreed_frame == frame_id

    def contradicts(self, frame_id: int) -> bool:
        """Whether the refinement of ``frame_id`` was rejected, did not converge, or was agreed with a contour
        found along fewer than ``refine_ok_contour`` of its lines, or no refined pose was agreed since a search
        find (:meth:`await_agreement`): the frame is not `ok`."""
        return self.awaiting or frame_id in (self.rejected_frame, self.weak_frame)


def recentred(particles: TranslationParticles, t_center: np.ndarray, K: np.ndarray, share: float,
              rng: np.random.Generator, jitter_px: float = 1.0, jitter_depth: float = 0.002
              ) -> TranslationParticles:
    """``particles`` with the ``share`` of lowest weight moved to ``t_center`` (3,) m (the codebook reference
    point's translation), jittered by ``jitter_px`` in the image and ``jitter_depth`` (fraction) in depth,
    and given the mean weight."""
    n = int(round(share * particles.n))
    if n <= 0:
        return particles
    idx = np.argsort(particles.log_w)[:n]
    uvz = particles.uvz.copy()
    target = translation_to_uvz(np.asarray(t_center, np.float64), K)
    uvz[idx, :2] = target[:2] + rng.normal(scale=jitter_px, size=(n, 2))
    uvz[idx, 2] = target[2] * (1.0 + rng.normal(scale=jitter_depth, size=n))
    w = particles.weights.copy()
    w[idx] = 1.0 / particles.n
    return TranslationParticles(uvz, np.log(w / w.sum()))


def refined_covariance(covariance: np.ndarray, refined: np.ndarray, K: np.ndarray, codebook,
                       params: FilterParams, measured_depth: bool = False) -> np.ndarray:
    """The published 6×6 covariance (x, y, z, rx, ry, rz; m², rad²) of the refined pose ``refined`` (4, 4):
    ``covariance`` (the filter's) with its translation block replaced by the contour's (docs/algorithm.md
    §15.5): σ_l = ``refined_lateral_px`` · |c| / f across the ray through the codebook's reference point c
    (``codebook.center_m`` posed, m) and σ_r = ``refined_scale_px`` · |c| / r_px along it, r_px = f · d / 2 / |c|
    the object's projected radius (d ``codebook.diameter_m``; f the mean focal of ``K`` (3, 3), px). With
    ``measured_depth`` the range is the filter's (§18.5), and so is the variance along the ray. The rotation block
    becomes (``refined_rotation_px`` / r_px)² I (rad²) unless that is None or ``codebook.symmetry`` is
    continuous (then the filter's stays). Unchanged when either translation parameter is None."""
    if params.refined_lateral_px is None or params.refined_scale_px is None:
        return covariance
    c = refined[:3, :3] @ np.asarray(getattr(codebook, "center_m", (0.0, 0.0, 0.0)), np.float64) + refined[:3, 3]
    rng = float(np.linalg.norm(c))
    f = 0.5 * float(K[0, 0] + K[1, 1])
    ray = c / rng
    sigma_l = params.refined_lateral_px * rng / f
    r_px = f * 0.5 * float(codebook.diameter_m) / rng
    var_r = (params.refined_scale_px * rng / r_px) ** 2
    if measured_depth and params.refine_range_from_depth:
        var_r = float(ray @ np.asarray(covariance, np.float64)[:3, :3] @ ray)
    out = np.array(covariance, dtype=np.float64)
    out[:3, :3] = sigma_l ** 2 * (np.eye(3) - np.outer(ray, ray)) + var_r * np.outer(ray, ray)
    out[:3, 3:] = 0.0
    out[3:, :3] = 0.0
    symmetric = (getattr(codebook, "symmetry", None) or {}).get("type", "none") == "continuous"
    if params.refined_rotation_px is not None and not symmetric:
        out[3:, 3:] = np.eye(3) * (params.refined_rotation_px / r_px) ** 2
    return out


def too_uncertain(covariance: np.ndarray, sight_point: np.ndarray, diameter_m: float, params: FilterParams) -> bool:
    """Whether a pose's own range uncertainty forbids `ok` (docs/algorithm.md §15.5): its standard deviation
    along the line of sight through ``sight_point`` (3,) m, camera frame — the codebook's reference point, the
    ray :func:`refined_covariance` builds the covariance about — (``covariance`` (6, 6) m²) above
    ``ok_max_range_sigma_d`` diameters. False when that parameter is None."""
    if params.ok_max_range_sigma_d is None:
        return False
    t = np.asarray(sight_point, dtype=np.float64)
    ray = t / max(float(np.linalg.norm(t)), 1e-12)
    var = float(ray @ np.asarray(covariance, np.float64)[:3, :3] @ ray)
    return var > (params.ok_max_range_sigma_d * diameter_m) ** 2


def published_refined(refined: np.ndarray, covariance: np.ndarray, status: str,
                      tracker) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """What a track publishes when its pose is the refined ``refined`` (4, 4): quaternion (4,) wxyz,
    translation (3,) m, the contour's covariance (:func:`refined_covariance`, from the filter's ``covariance``)
    and ``status``, `ok` turned `stale` when the pose is :func:`too_uncertain`. ``tracker``: the track's
    :class:`~rbpose.filter_worker.rbpf.RBPFTracker` (its K, codebook, params, and whether depth was measured)."""
    p, cb = tracker.params, tracker.codebook
    cov = refined_covariance(covariance, refined, tracker.K, cb, p,
                             measured_depth=tracker.life.depth_agreement is not None)
    translation = refined[:3, 3].copy()
    sight = refined[:3, :3] @ np.asarray(getattr(cb, "center_m", (0.0, 0.0, 0.0)), np.float64) + translation
    if status == "ok" and too_uncertain(cov, sight, float(cb.diameter_m), p):
        status = "stale"  # its range is not known to the precision `ok` promises
    return matrix_to_quaternion(refined[:3, :3]), translation, cov, status
