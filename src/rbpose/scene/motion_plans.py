"""The planned motions of the harder synthetic-scene options (``rbpose.scene.synth.SynthConfig``): an orbit of
the annotated objects about a common centre, an occluder sweeping across the target a set number of times
hiding a drawn fraction of it, and a pose jump while the objects are fully hidden.

:class:`MotionPlanner` rewrites a scene's annotated paths in place (``paths``: one ``(t (n, 3) m, R (n, 3, 3))``
per object, the mesh origin's translation and rotation in the camera frame) and records what it planned
(``passes``, ``jump``, ``unjumped``). Each plan draws from the random stream it is given, so a default scene
draws nothing from them and stays as it was before they existed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from rbpose.common.geometry import axis_angle_to_matrix, project_points

if TYPE_CHECKING:
    from rbpose.scene.objects import ObjectInfo
    from rbpose.scene.synth import SynthConfig

__all__ = ["MotionPlanner"]


class MotionPlanner:
    """Plans over ``paths`` of ``infos`` seen through ``K`` (3, 3); ``hull_points(info)`` gives an object's mesh
    vertices (V, 3) relative to its reference point, for silhouettes."""

    def __init__(self, infos: list[ObjectInfo], paths: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray,
                 config: SynthConfig, n_frames: int, hull_points: Callable[[ObjectInfo], np.ndarray]) -> None:
        self.infos, self._paths, self.K, self.config, self.n_frames = infos, paths, K, config, n_frames
        self._hull_points = hull_points
        self.passes: list[dict] = []  # planned occluder passes: frame, drawn and planned hidden fraction
        self.jump: dict | None = None  # the pose jump: frame, translation (m), rotation (deg)
        self.unjumped: list[tuple[np.ndarray, np.ndarray]] | None = None  # the paths without the jump

    def _reference_path(self, k: int) -> np.ndarray:
        """Camera-frame path (n, 3) of annotated object ``k``'s reference point (its bounding-box centre)."""
        t, R = self._paths[k]
        return t + R @ self.infos[k].center_m

    def _set_reference_path(self, k: int, p: np.ndarray) -> None:
        """Move annotated object ``k`` so that its reference point follows ``p`` (n, 3); rotations unchanged."""
        _, R = self._paths[k]
        self._paths[k] = (p - R @ self.infos[k].center_m, R)

    def _backproject(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        K = self.K
        return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)

    def plan_orbit(self, rng: np.random.Generator) -> None:
        """Every annotated object on one circle about a common centre, equally spaced, object 0 nearest at
        the first frame; the circle's plane is tilted out of the camera's x-z plane so they cross in the image."""
        cfg, K, n = self.config, self.K, self.n_frames
        u_c = K[0, 2] + rng.uniform(-0.1, 0.1) * cfg.width
        v_c = K[1, 2] + rng.uniform(-0.1, 0.1) * cfg.height
        z_c = 0.5 * (cfg.z_range[0] + cfg.z_range[1])
        centre = self._backproject(np.array(u_c), np.array(v_c), np.array(z_c))
        tilt = np.radians(cfg.orbit_tilt_deg)
        e1, e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, -np.sin(tilt), np.cos(tilt)])  # far side higher up
        omega = float(rng.choice([-1.0, 1.0])) * 2 * np.pi / (cfg.orbit_period_s * cfg.fps)
        for k in range(len(self.infos)):
            theta = -np.pi / 2 + omega * np.arange(n) + 2 * np.pi * k / len(self.infos)
            p = centre + cfg.orbit_radius_m * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)
            self._set_reference_path(k, p)

    def plan_passes(self, rng: np.random.Generator) -> None:
        """Annotated object 1 sweeps sideways across object 0, ``occluder_gap_m`` nearer, crossing it
        ``occluder_passes`` times (away from it at the first and last frame). At each crossing its vertical
        offset is set so that its silhouette (convex hull) covers a fraction drawn from ``occluder_hide`` of the
        target's; between crossings the offset is interpolated. The target's sideways image motion is halved
        about the image centre so that there is room on both of its sides, and the occluder's silhouette is
        kept inside the image where it fits (the occluder is tracked too: it should not leave the view)."""
        if len(self.infos) < 2:
            raise ValueError("occluder_passes needs two annotated objects: the target first, the occluder second")
        cfg, K, n, N = self.config, self.K, self.n_frames, self.config.occluder_passes
        tgt, occ = self.infos[0], self.infos[1]
        R0, R1 = self._paths[0][1], self._paths[1][1]
        p0 = self._reference_path(0)
        uv0 = project_points(p0, K)
        uv0[:, 0] = K[0, 2] + 0.5 * (uv0[:, 0] - K[0, 2])
        p0 = self._backproject(uv0[:, 0], uv0[:, 1], p0[:, 2])
        self._set_reference_path(0, p0)
        z1 = np.maximum(p0[:, 2] - cfg.occluder_gap_m, 0.25)
        pts0, pts1 = self._hull_points(tgt), self._hull_points(occ)

        def hull(points: np.ndarray, R: np.ndarray, p: np.ndarray) -> np.ndarray:
            return project_points(points @ R.T + p, K)

        axis_c = self._backproject(np.full(n, K[0, 2]), np.full(n, K[1, 2]), z1)
        occ_hulls = [hull(pts1, R1[i], axis_c[i]) - K[:2, 2] for i in range(n)]  # about its reference point
        half_w = np.array([np.ptp(hull(pts0, R0[i], p0[i])[:, 0]) / 2 + np.ptp(occ_hulls[i][:, 0]) / 2
                           for i in range(n)])
        amplitude = 1.05 * half_w + 10.0  # px: the two silhouettes apart at the turning points
        s = (np.arange(n) + 0.5) / n
        du = float(rng.choice([-1.0, 1.0])) * amplitude * np.cos(np.pi * N * s)
        crossings = [int(round((k + 0.5) / N * n - 0.5)) for k in range(N)]
        drawn = rng.uniform(*cfg.occluder_hide, size=N)
        offsets = []
        for c, h in zip(crossings, drawn, strict=True):
            h0 = hull(pts0, R0[c], p0[c])

            def hidden(dv: float, c: int = c, h0: np.ndarray = h0) -> float:
                p1 = self._backproject(np.array(uv0[c, 0]), np.array(uv0[c, 1] + dv), np.array(z1[c]))
                return _hull_overlap(h0, hull(pts1, R1[c], p1))

            sign = -1.0 if uv0[c, 1] > K[1, 2] else 1.0  # offset towards the image centre
            lo, hi = 0.0, float(np.ptp(h0[:, 1]) + np.ptp(occ_hulls[c][:, 1]))
            if hidden(0.0) > h:
                for _ in range(24):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if hidden(sign * mid) > h else (lo, mid)
            offsets.append(sign * (0.5 * (lo + hi) if hidden(0.0) > h else 0.0))
        dv_path = np.interp(np.arange(n), crossings, offsets)
        uv1 = np.stack([uv0[:, 0] + du, uv0[:, 1] + dv_path], axis=1)
        size = np.array([cfg.width - 1, cfg.height - 1], dtype=np.float64)
        for i in range(n):  # the occluder's silhouette inside the image where it fits
            lo_i, hi_i = -occ_hulls[i].min(axis=0) + 2, size - occ_hulls[i].max(axis=0) - 2
            uv1[i] = np.where(lo_i <= hi_i, np.clip(uv1[i], lo_i, hi_i), uv1[i])
        p1 = self._backproject(uv1[:, 0], uv1[:, 1], z1)
        self._set_reference_path(1, p1)
        for c, h in zip(crossings, drawn, strict=True):
            self.passes.append({"frame": c, "drawn_hidden": round(float(h), 4), "planned_hidden": round(
                _hull_overlap(hull(pts0, R0[c], p0[c]), hull(pts1, R1[c], p1[c])), 4)})

    def plan_jump(self, rng: np.random.Generator) -> None:
        """In the middle of the full occlusion every annotated object's reference point jumps by
        ``occlusion_jump_m`` and its rotation by ``occlusion_jump_deg`` (one random direction and axis for all,
        the first of up to 200 draws that keeps every object in view and in depth range)."""
        cfg, n = self.config, self.n_frames
        j = int(cfg.occlusion_start) + cfg.occlusion_frames // 2
        if not 0 < j < n:
            return
        self.unjumped = [(t.copy(), R.copy()) for t, R in self._paths]
        refs = [self._reference_path(k)[j:] for k in range(len(self.infos))]
        best, best_score = None, -np.inf
        for _ in range(200):
            d = rng.normal(size=3)
            d *= cfg.occlusion_jump_m / max(float(np.linalg.norm(d)), 1e-12)
            a = rng.normal(size=3)
            a *= np.radians(cfg.occlusion_jump_deg) / max(float(np.linalg.norm(a)), 1e-12)
            score = self._in_view_score([p + d for p in refs])
            if score > best_score:
                best, best_score = (d, a), score
            if score >= 0:
                break
        d, a = best
        Rj = axis_angle_to_matrix(a)
        for k, info in enumerate(self.infos):
            t, R = self._paths[k]
            c = R[j:] @ info.center_m
            R_new = Rj @ R[j:]
            t_new = t[j:] + d + c - R_new @ info.center_m  # the reference point moves by d exactly
            self._paths[k] = (np.concatenate([t[:j], t_new]), np.concatenate([R[:j], R_new]))
        self.jump = {"frame": j, "translation_m": [round(float(x), 5) for x in d],
                     "rotation_deg": round(float(np.degrees(np.linalg.norm(a))), 3), "in_view": bool(best_score >= 0)}

    def _in_view_score(self, paths: list[np.ndarray]) -> float:
        """Smallest distance (px) of the points' projections inside the image margins, or a large negative
        number when a depth leaves the scene's depth range (by more than 10 %); >= 0: all in view."""
        cfg = self.config
        p = np.concatenate(paths)
        if p[:, 2].min() < 0.9 * cfg.z_range[0] or p[:, 2].max() > 1.1 * cfg.z_range[1]:
            return -1e9 + float(-np.abs(p[:, 2] - np.clip(p[:, 2], *cfg.z_range)).max())
        uv = project_points(p, self.K)
        m = cfg.margin_px
        return float(np.min([uv[:, 0] - m, cfg.width - 1 - m - uv[:, 0], uv[:, 1] - m, cfg.height - 1 - m - uv[:, 1]]))


def _hull_overlap(target_uv: np.ndarray, occluder_uv: np.ndarray, scale: float = 0.5) -> float:
    """Fraction of the convex hull of ``target_uv`` (P, 2) px covered by the convex hull of ``occluder_uv``
    (rasterised at ``scale`` of the pixel size)."""
    import cv2

    both = np.vstack([target_uv, occluder_uv])
    lo = both.min(axis=0)
    size = np.ceil((both.max(axis=0) - lo) * scale).astype(int) + 3
    masks = []
    for uv in (target_uv, occluder_uv):
        m = np.zeros((size[1], size[0]), np.uint8)
        hull = cv2.convexHull(np.round((uv - lo) * scale + 1).astype(np.int32))
        cv2.fillConvexPoly(m, hull, 1)
        masks.append(m.astype(bool))
    area = masks[0].sum()
    return float((masks[0] & masks[1]).sum() / area) if area else 0.0
