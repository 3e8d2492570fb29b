"""Scoring of recorded tracking runs (``rbpose watch --record DIR``) against their ground truth.

Pure functions over the recording's JSON lines (no bus): match every ground-truth object of every frame with
the estimate of the track following it, compute the errors with :mod:`rbpose.evaluation.metrics`, and the
run's timing figures (pose rate, latency). A ground-truth frame without an estimate counts as a failure
(infinite error), so dropping frames lowers the AUC.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rbpose.common.geometry import quaternion_to_matrix
from rbpose.evaluation import metrics
from rbpose.evaluation.results import FrameRecord, recorded_covariance, summarise


@dataclass
class Recording:
    """The JSON-line files of one run: ``poses``, ``gt`` and ``frames`` lists of dicts."""

    poses: list[dict] = field(default_factory=list)
    gt: list[dict] = field(default_factory=list)
    frames: list[dict] = field(default_factory=list)

    @classmethod
    def load(cls, folder: str | Path) -> Recording:
        folder = Path(folder)
        out = cls()
        for name in ("poses", "gt", "frames"):
            p = folder / f"{name}.jsonl"
            if p.is_file():
                rows = []
                for line in p.read_text().splitlines():
                    line = line.strip()
                    if line:
                        try:
                            rows.append(json.loads(line))
                        except json.JSONDecodeError:
                            continue  # a line cut by a stop
                setattr(out, name, rows)
        return out


@dataclass
class ObjectModel:
    """What scoring needs of an object: model points (P, 3) metres, diameter (m), symmetric (use ADD-S)."""

    points: np.ndarray
    diameter_m: float
    symmetric: bool = False


@dataclass
class ScoredFrame:
    """Per-frame row: ground truth and estimate side by side (``est_*`` NaN without an estimate)."""

    track: str
    object: str
    frame_id: int
    time_s: float
    gt_t: np.ndarray
    gt_R: np.ndarray
    est_t: np.ndarray
    est_R: np.ndarray
    status: str
    record: FrameRecord


def _pose(d: dict) -> tuple[np.ndarray, np.ndarray]:
    return quaternion_to_matrix(np.asarray(d["q"], float)), np.asarray(d["t"], float)


def score(
    rec: Recording,
    models: dict[str, ObjectModel],
    tracks: dict[str, tuple[str, str]] | None = None,
    hold_last_s: float | None = None,
) -> list[ScoredFrame]:
    """Errors of every (track, ground-truth frame). ``tracks``: track -> (object, camera); by default from
    the poses (each track follows the ground-truth object of its name on its camera).

    ``hold_last_s``: a frame the tracker skipped (it publishes at most one pose per frame and skips frames
    while busy) is scored with the track's latest earlier estimate if that is at most this old: what a
    real-time consumer holds at that moment (status "held"). None: a skipped frame is a failure."""
    if tracks is None:
        tracks = {}
        for p in rec.poses:
            tracks.setdefault(p["track"], (p["object"], p["camera"]))
    by_key: dict[tuple[str, int], dict] = {}
    for p in rec.poses:
        by_key[(p["track"], int(p["frame_id"]))] = p
    gt_sorted = sorted(rec.gt, key=lambda g: (g["camera"], g["frame_id"]))
    out: list[ScoredFrame] = []
    for track, (obj, cam) in sorted(tracks.items()):
        model = models[obj]
        frames = [g for g in gt_sorted if g["camera"] == cam]
        if not frames:
            continue
        t0 = frames[0]["stamp_ns"]
        held: dict | None = None
        for g in frames:
            gobj = next((o for o in g["objects"] if o["object"] == obj), None)
            if gobj is None:
                continue
            R_gt, t_gt = _pose(gobj)
            est = by_key.get((track, int(g["frame_id"])))
            time_s = (g["stamp_ns"] - t0) / 1e9
            status = None
            if est is not None:
                held = est
            elif held is not None and hold_last_s is not None:
                if (g["stamp_ns"] - held["stamp_ns"]) / 1e9 <= hold_last_s:
                    est, status = held, "held"
            if est is None:
                rec_ = FrameRecord.missing(
                    obj, g["frame_id"], model.diameter_m, model.symmetric, time_s=time_s, status="missing"
                )
                out.append(
                    ScoredFrame(
                        track,
                        obj,
                        g["frame_id"],
                        time_s,
                        t_gt,
                        R_gt,
                        np.full(3, np.nan),
                        np.full((3, 3), np.nan),
                        "missing",
                        rec_,
                    )
                )
                continue
            R, t = _pose(est)
            status = status or est["status"]
            errs = metrics.pose_errors(model.points, R, t, R_gt, t_gt)
            nees_t, nees_r = metrics.pose_nees(R, t, R_gt, t_gt, recorded_covariance(est), model.symmetric)
            rec_ = FrameRecord.from_errors(
                obj,
                g["frame_id"],
                errs,
                model.diameter_m,
                model.symmetric,
                time_s=time_s,
                status=status,
                confidence=est["confidence"],
                refined=bool(est.get("refined", False)),
                translation_nees=nees_t,
                rotation_nees=nees_r,
            )
            out.append(ScoredFrame(track, obj, g["frame_id"], time_s, t_gt, R_gt, t, R, status, rec_))
    return out


def timing(rec: Recording) -> dict:
    """Pose rate (Hz, per track, between the first and last pose), latency (frame published -> pose
    published) p50 / p99 in ms, frames published and poses per status."""
    per_track: dict[str, list[dict]] = {}
    for p in rec.poses:
        per_track.setdefault(p["track"], []).append(p)
    rates = []
    for items in per_track.values():
        ts = sorted(p["publish_ns"] for p in items)
        if len(ts) >= 2 and ts[-1] > ts[0]:
            rates.append((len(ts) - 1) / ((ts[-1] - ts[0]) / 1e9))
    lat = np.array([p["latency_ms"]["total"] for p in rec.poses if "total" in p.get("latency_ms", {})])
    statuses: dict[str, int] = {}
    for p in rec.poses:
        statuses[p["status"]] = statuses.get(p["status"], 0) + 1
    fts = sorted(f["publish_ns"] for f in rec.frames if f.get("publish_ns"))
    frame_rate = (len(fts) - 1) / ((fts[-1] - fts[0]) / 1e9) if len(fts) >= 2 and fts[-1] > fts[0] else None
    return {
        "frames": len(rec.frames) or len(rec.gt),
        "frame_rate_hz": None if frame_rate is None else round(frame_rate, 2),
        "poses": len(rec.poses),
        "pose_rate_hz": round(float(np.mean(rates)), 2) if rates else 0.0,
        "latency_ms": {
            "p50": round(float(np.percentile(lat, 50)), 2) if lat.size else None,
            "p99": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
            "max": round(float(lat.max()), 2) if lat.size else None,
        },
        "poses_by_status": statuses,
        "particles": particle_counts(rec.poses),
    }


def particle_counts(poses: list[dict]) -> dict:
    """What the compute budget chose (docs/algorithm.md §16) over recorded poses: particle counts min / p10 /
    p50 / max and the median round-trip target (ms); empty for recordings without them (budget unsaid)."""
    n = np.array([p.get("n_particles", 0) for p in poses], dtype=float)
    n = n[n > 0]
    if not n.size:
        return {}
    target = np.array([p.get("budget_ms", 0.0) for p in poses], dtype=float)
    target = target[target > 0]
    return {"min": int(n.min()), "p10": float(np.percentile(n, 10)), "p50": float(np.median(n)), "max": int(n.max()),
            "budget_ms_p50": round(float(np.median(target)), 2) if target.size else None}


def summary(scored: list[ScoredFrame]) -> dict:
    """Metrics of the scored frames (see :func:`rbpose.evaluation.results.summarise`)."""
    return summarise([s.record for s in scored])


def reacquisition_s(scored: list[ScoredFrame], occlusion: tuple[float, float], threshold_m: float) -> float | None:
    """Seconds after the end of the occlusion ``(start_s, end_s)`` until the ADD(-S) error is back below
    ``threshold_m`` (None if never)."""
    _, end = occlusion
    for s in sorted(scored, key=lambda s: s.time_s):
        if s.time_s < end:
            continue
        err = s.record.adds_m if s.record.symmetric else s.record.add_m
        if math.isfinite(err) and err < threshold_m and s.status in ("ok", "held"):
            return round(s.time_s - end, 3)
    return None
