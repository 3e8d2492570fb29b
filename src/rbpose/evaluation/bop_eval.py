"""Scoring of tracking runs on BOP-format datasets (the pure part of ``rbpose eval``).

A run plays each scene of a dataset through the services and records the poses (``rbpose watch --record``).
This module turns what was recorded into BOP estimates and scores them against the dataset's ground truth:

- :class:`ObjectSpec` what scoring needs of one BOP object (model points in metres, diameter, symmetries);
  :func:`symmetries_from_models_info` reads the BOP ``models_info.json`` symmetries (mm) into (S, 4, 4) m.
- :func:`track_id` / :func:`camera_id` the bus names ``rbpose eval`` gives to a scene's camera and tracks.
- :func:`init_box` the 2D box a ``first-box`` track starts from (the visible box of ``scene_gt_info``).
- :func:`estimates_from_poses` recorded pose dicts -> one :class:`~rbpose.evaluation.results.BopEstimate`
  per (scene, image, object): camera frame ``k`` of a scene is its ``k``-th image id; BOP's ``time`` is the
  slowest pose latency of the image (BOP wants one time per image).
- :func:`score_scene` one :class:`EvalFrame` per annotated instance of a tracked object in every image: its
  ADD, ADD-S, rotation and translation errors (every model point) and optionally MSSD / MSPD (a subsample of
  at most ``bop_points`` points, over the symmetry transformations). An image without an estimate scores
  ``inf`` (a failure), so dropped frames lower every metric.
- :func:`summarise_eval` :func:`rbpose.evaluation.results.summarise` (YCB-Video AUCs, ADD(-S) < 0.1 d,
  error statistics) plus the BOP average recalls of MSSD and MSPD.

Conventions: :mod:`rbpose.common.geometry` (metres, ``x_cam = R @ x_obj + t``, OpenCV camera).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from rbpose.common.geometry import project_points, quaternion_to_matrix
from rbpose.evaluation import metrics
from rbpose.evaluation.results import BopEstimate, FrameRecord, recorded_covariance, summarise

__all__ = [
    "ObjectSpec",
    "EvalFrame",
    "symmetries_from_models_info",
    "has_symmetries",
    "track_id",
    "camera_id",
    "init_box",
    "estimates_from_poses",
    "score_scene",
    "summarise_eval",
    "MSSD_THRESHOLDS",
    "MSPD_THRESHOLDS_PX",
]

MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
"""MSSD correctness thresholds of the BOP challenge, as fractions of the object diameter."""

MSPD_THRESHOLDS_PX = np.arange(5.0, 51.0, 5.0)
"""MSPD correctness thresholds of the BOP challenge (px), for a 640 px wide image (scaled by width / 640)."""


@dataclass(frozen=True)
class ObjectSpec:
    """One BOP object as scoring sees it.

    ``obj_id`` BOP id; ``name`` the tracked object (the model's object name); ``points`` (P, 3) model points
    in metres, object frame; ``diameter_m``; ``symmetric``: ADD(-S) uses ADD-S; ``symmetries`` (S, 4, 4)
    object-frame symmetry transformations in metres (identity first) for MSSD / MSPD.
    """

    obj_id: int
    name: str
    points: np.ndarray
    diameter_m: float
    symmetric: bool = False
    symmetries: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.all(np.isfinite(p)):
            raise ValueError(f"object {self.obj_id}: points must be a finite (P, 3) array, got {p.shape}")
        if not (math.isfinite(self.diameter_m) and self.diameter_m > 0):
            raise ValueError(f"object {self.obj_id}: diameter must be > 0 m, got {self.diameter_m}")
        object.__setattr__(self, "points", p)


@dataclass
class EvalFrame:
    """One annotated instance of a tracked object in one image, with its estimate (if any) and errors.

    ``gt_R`` (3, 3), ``gt_t`` (3,) m; ``estimate`` None when the tracker gave no pose for the image;
    ``record`` the errors (``frame`` = BOP image id); ``image_width`` px (MSPD thresholds scale with it).
    """

    scene_id: int
    im_id: int
    obj_id: int
    gt_R: np.ndarray
    gt_t: np.ndarray
    estimate: BopEstimate | None
    status: str
    record: FrameRecord
    image_width: int


def has_symmetries(entry: Mapping | None) -> bool:
    """Whether a ``models_info.json`` entry lists any (continuous or discrete) symmetry."""
    return bool(entry) and bool(entry.get("symmetries_continuous") or entry.get("symmetries_discrete"))


def symmetries_from_models_info(entry: Mapping | None, continuous_steps: int = 360) -> np.ndarray:
    """Symmetry transformations (S, 4, 4), metres, of a BOP ``models_info.json`` entry (identity first).

    BOP stores ``symmetries_discrete`` as 16 row-major values with the translation in mm and
    ``symmetries_continuous`` as ``{"axis": [3], "offset": [3] mm}``; a continuous symmetry is sampled in
    ``continuous_steps`` rotations (:func:`rbpose.evaluation.metrics.symmetry_transformations`).
    """
    if not entry:
        return np.eye(4)[None]
    discrete = []
    for i, values in enumerate(entry.get("symmetries_discrete") or []):
        D = np.asarray(values, dtype=np.float64)
        if D.size != 16:
            raise ValueError(f"symmetries_discrete[{i}] must have 16 values, got {D.size}")
        D = D.reshape(4, 4).copy()
        D[:3, 3] /= 1000.0
        discrete.append(D)
    continuous = [
        (np.asarray(c["axis"], dtype=np.float64), np.asarray(c.get("offset", (0, 0, 0)), dtype=np.float64) / 1000.0)
        for c in entry.get("symmetries_continuous") or []
    ]
    return metrics.symmetry_transformations(discrete, continuous[:1], continuous_steps)


def camera_id(scene_id: int) -> str:
    """Bus id of the camera that plays scene ``scene_id``."""
    return f"scene-{int(scene_id):06d}"


def track_id(scene_id: int, obj_id: int) -> str:
    """Bus id of the track of object ``obj_id`` in scene ``scene_id``."""
    return f"s{int(scene_id):06d}-obj{int(obj_id):06d}"


def init_box(
    gt_info: Mapping | None, points: np.ndarray, T_cam_obj: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[float, float, float, float]:
    """Box (x, y, w, h) px a ``first-box`` track starts from: ``bbox_visib`` of the ``scene_gt_info`` entry
    when it is non-empty, else the box of the model ``points`` (P, 3) m projected with ``T_cam_obj`` (4, 4)
    and ``K`` (3, 3), clipped to the ``width`` x ``height`` image. ValueError if the object is not in view."""
    if gt_info:
        box = gt_info.get("bbox_visib")
        if box is not None and len(box) == 4 and box[2] > 0 and box[3] > 0:
            return tuple(float(v) for v in box)  # type: ignore[return-value]
    T = np.asarray(T_cam_obj, dtype=np.float64)
    cam = np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    cam = cam[cam[:, 2] > 1e-6]
    if len(cam) == 0:
        raise ValueError("object is behind the camera: no box to start from")
    uv = project_points(cam, np.asarray(K, dtype=np.float64))
    x0, y0 = np.clip(uv.min(axis=0), 0, [width, height])
    x1, y1 = np.clip(uv.max(axis=0), 0, [width, height])
    if x1 - x0 < 1 or y1 - y0 < 1:
        raise ValueError("object is outside the image: no box to start from")
    return float(x0), float(y0), float(x1 - x0), float(y1 - y0)


def estimates_from_poses(
    poses: Iterable[Mapping],
    tracks: Mapping[str, tuple[int, int]],
    image_ids: Mapping[int, Sequence[int]],
    hold_frames: int = 0,
) -> tuple[list[BopEstimate], dict[tuple[int, int, int], str]]:
    """BOP estimates of recorded poses (dicts of ``rbpose watch --record``'s ``poses.jsonl``).

    ``tracks``: track id -> (scene_id, obj_id) (other tracks are ignored); ``image_ids``: scene_id -> its
    image ids in playing order (camera frame ``k`` is image ``image_ids[k]``). The last pose of a track for
    a frame wins. ``score`` is the tracker confidence; ``time`` (s) the largest frame-to-pose latency over the
    image's estimates. Returns the estimates sorted by (scene, image, object) and their tracker statuses.

    ``hold_frames`` > 0 (real time): a frame without its own pose gets the track's latest earlier pose if that is
    at most ``hold_frames`` frames older — the pose a real-time consumer holds then — with status ``"held"``
    (the same rule as the demo's scoring, :func:`rbpose.evaluation.tracking.score` with ``hold_last_s``).
    """
    latest: dict[tuple[int, int, int], Mapping] = {}
    own: dict[tuple[str, int], Mapping] = {}  # (track, frame index) -> its last pose
    for p in poses:
        key = tracks.get(p.get("track"))
        if key is None:
            continue
        scene_id, obj_id = key
        ids = image_ids[scene_id]
        k = int(p["frame_id"])
        if not 0 <= k < len(ids):
            continue
        latest[(scene_id, int(ids[k]), obj_id)] = p
        own[(p["track"], k)] = p
    held: set[tuple[int, int, int]] = set()
    if hold_frames > 0:
        for track, (scene_id, obj_id) in tracks.items():
            last_k = None
            for k, image_id in enumerate(image_ids.get(scene_id, ())):
                if (track, k) in own:
                    last_k = k
                elif last_k is not None and k - last_k <= hold_frames:
                    latest[(scene_id, int(image_id), obj_id)] = own[(track, last_k)]
                    held.add((scene_id, int(image_id), obj_id))
    image_time: dict[tuple[int, int], float] = {}
    for (s, i, _), p in latest.items():
        lat = p.get("latency_ms", {}).get("total")
        t = float(lat) / 1000.0 if lat is not None and math.isfinite(float(lat)) else -1.0
        image_time[(s, i)] = max(image_time.get((s, i), -1.0), t)
    out, statuses = [], {}
    for (s, i, o), p in sorted(latest.items()):
        R = quaternion_to_matrix(np.asarray(p["q"], dtype=np.float64))
        t = np.asarray(p["t"], dtype=np.float64)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            continue
        conf = float(p.get("confidence", math.nan))
        out.append(BopEstimate(s, i, o, conf if math.isfinite(conf) else 0.0, R, t, image_time[(s, i)],
                               refined=bool(p.get("refined", False)) and (s, i, o) not in held,
                               cov=recorded_covariance(p)))
        statuses[(s, i, o)] = "held" if (s, i, o) in held else str(p.get("status", ""))
    return out, statuses


def _bop_subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """Every k-th point, at most ``max_points`` (deterministic; bounds the MSSD/MSPD cost with symmetries)."""
    if len(points) <= max_points:
        return points
    return points[:: int(math.ceil(len(points) / max_points))]


def score_scene(
    scene_id: int,
    ground_truth: Mapping[int, Sequence[tuple[int, np.ndarray]]],
    cameras: Mapping[int, np.ndarray],
    estimates: Iterable[BopEstimate],
    objects: Mapping[int, ObjectSpec],
    statuses: Mapping[tuple[int, int, int], str] | None = None,
    image_width: int = 640,
    bop_metrics: bool = True,
    bop_points: int = 1000,
) -> list[EvalFrame]:
    """Errors of every annotated instance of the ``objects`` (obj_id -> spec) in scene ``scene_id``.

    ``ground_truth``: im_id -> [(obj_id, T_cam_obj (4, 4) m)] (only the first instance of an object in an
    image is scored); ``cameras``: im_id -> K (3, 3); ``estimates`` of any scenes (those of other scenes are
    ignored); ``statuses`` (scene, im, obj) -> tracker status. ``bop_metrics`` adds MSSD (m) and MSPD (px).
    """
    statuses = statuses or {}
    by_key = {(e.im_id, e.obj_id): e for e in estimates if e.scene_id == scene_id}
    sub = {o: _bop_subsample(spec.points, bop_points) for o, spec in objects.items()}
    out: list[EvalFrame] = []
    for im_id in sorted(ground_truth):
        seen: set[int] = set()
        for obj_id, T in ground_truth[im_id]:
            if obj_id not in objects or obj_id in seen:
                continue
            seen.add(obj_id)
            spec = objects[obj_id]
            T = np.asarray(T, dtype=np.float64)
            R_gt, t_gt = T[:3, :3], T[:3, 3]
            est = by_key.get((im_id, obj_id))
            if est is None:
                rec = FrameRecord.missing(spec.name, im_id, spec.diameter_m, spec.symmetric, status="missing")
                out.append(EvalFrame(scene_id, im_id, obj_id, R_gt, t_gt, None, "missing", rec, image_width))
                continue
            mssd = mspd = None
            if bop_metrics:
                mssd = metrics.mssd_error(sub[obj_id], est.R, est.t_m, R_gt, t_gt, spec.symmetries)
                mspd = metrics.mspd_error(sub[obj_id], est.R, est.t_m, R_gt, t_gt, cameras[im_id], spec.symmetries)
            errors = metrics.PoseErrors(
                add_m=metrics.add_error(spec.points, est.R, est.t_m, R_gt, t_gt),
                adds_m=metrics.adds_error(spec.points, est.R, est.t_m, R_gt, t_gt),
                rotation_error_deg=metrics.rotation_error_deg(est.R, R_gt),
                translation_error_m=metrics.translation_error_m(est.t_m, t_gt),
                mssd_m=mssd,
                mspd_px=mspd,
            )
            status = statuses.get((scene_id, im_id, obj_id), "")
            nees_t, nees_r = metrics.pose_nees(est.R, est.t_m, R_gt, t_gt, est.cov, spec.symmetric)
            rec = FrameRecord.from_errors(
                spec.name, im_id, errors, spec.diameter_m, spec.symmetric, status=status, confidence=est.score,
                refined=est.refined, translation_nees=nees_t, rotation_nees=nees_r,
            )
            out.append(EvalFrame(scene_id, im_id, obj_id, R_gt, t_gt, est, status, rec, image_width))
    return out


def _average_recall(errors: np.ndarray, thresholds: np.ndarray) -> float | None:
    """Mean over ``thresholds`` (T,) or (N, T) of the percentage of ``errors`` (N,) below them (inf fails)."""
    if len(errors) == 0:
        return None
    th = np.broadcast_to(thresholds, (len(errors), thresholds.shape[-1]))
    return float(100.0 * np.mean(errors[:, None] < th))


def _bop_group(frames: Sequence[EvalFrame]) -> dict[str, float | None]:
    mssd = np.array([f.record.mssd_m if f.estimate is not None else math.inf for f in frames])
    mspd = np.array([f.record.mspd_px if f.estimate is not None else math.inf for f in frames])
    if np.any(np.isnan(mssd)):  # MSSD / MSPD were not computed
        return {"mssd_recall": None, "mspd_recall": None, "mssd_m_median": None, "mspd_px_median": None}
    diam = np.array([f.record.diameter_m for f in frames])
    scale = np.array([f.image_width / 640.0 for f in frames])
    finite_mssd, finite_mspd = mssd[np.isfinite(mssd)], mspd[np.isfinite(mspd)]
    return {
        "mssd_recall": _average_recall(mssd, diam[:, None] * MSSD_THRESHOLDS[None]),
        "mspd_recall": _average_recall(mspd, scale[:, None] * MSPD_THRESHOLDS_PX[None]),
        "mssd_m_median": float(np.median(finite_mssd)) if len(finite_mssd) else None,
        "mspd_px_median": float(np.median(finite_mspd)) if len(finite_mspd) else None,
    }


def summarise_eval(frames: Sequence[EvalFrame]) -> dict[str, object]:
    """:func:`rbpose.evaluation.results.summarise` of the frames' records, each group (``objects``/<name>,
    ``all``) extended with ``mssd_recall`` / ``mspd_recall`` (BOP average recalls, 0–100, over
    :data:`MSSD_THRESHOLDS` x diameter and :data:`MSPD_THRESHOLDS_PX` x width / 640; None when not computed)
    and the MSSD (m) / MSPD (px) medians; ``mean_over_objects`` gets the two recalls too."""
    out = summarise([f.record for f in frames])
    by_object: dict[str, list[EvalFrame]] = {}
    for f in frames:
        by_object.setdefault(f.record.object_name, []).append(f)
    for name, group in by_object.items():
        out["objects"][name].update(_bop_group(group))  # type: ignore[index]
    out["all"].update(_bop_group(frames))  # type: ignore[union-attr]
    for key in ("mssd_recall", "mspd_recall"):
        vals = [s[key] for s in out["objects"].values() if s.get(key) is not None]  # type: ignore[union-attr]
        out["mean_over_objects"][key] = float(np.mean(vals)) if vals else None  # type: ignore[index]
    return out
