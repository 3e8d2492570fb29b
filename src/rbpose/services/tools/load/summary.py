"""Summaries of a load run: pure functions over what was recorded (per track, worker, process; the soak
timeline and its stability verdict; whether a configuration held)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .config import Criteria
from .recorder import PoseRecord


def percentiles(values: Sequence[float]) -> dict:
    a = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "max": round(float(a.max()), 2),
    }


def summarise_tracks(
    poses: Sequence[PoseRecord],
    frames: Sequence[tuple[str, int, int]],
    tracks: dict[str, tuple[str, str]],
    window_ns: tuple[int, int],
) -> tuple[list[dict], list[dict]]:
    """Per-track and per-camera figures over the window ``(t0, t1)`` (wall ns, publish times).

    ``tracks``: track -> (object, camera). A track's ``pose_rate_hz`` counts its poses published in the window,
    ``measured_rate_hz`` only those from a scoring reply of their own frame (the reply's encode time is in the
    pose's latency; a frame only predicted has none), whatever their status — a `stale` pose may be measured and
    not confirmed (lifecycle.py) — and ``ok_rate_hz`` those published `ok`; ``frames_published`` are its camera's
    frames published in the window and ``frames_skipped`` those of them without a pose of the track (a pose
    published after the window still counts: the caller waits a moment before taking the snapshot).
    """
    t0, t1 = window_ns
    dur = (t1 - t0) / 1e9
    if dur <= 0:
        raise ValueError(f"empty measurement window {window_ns}")
    frames_in: dict[str, set[int]] = {}
    for cam, fid, pub in frames:
        if t0 <= pub <= t1:
            frames_in.setdefault(cam, set()).add(fid)
    by_track: dict[str, list[PoseRecord]] = {}
    for p in poses:
        by_track.setdefault(p.track, []).append(p)
    rows = []
    for track, (obj, cam) in sorted(tracks.items()):
        items = by_track.get(track, [])
        inside = [p for p in items if t0 <= p.publish_ns <= t1]
        measured = [p for p in inside if np.isfinite(p.encode_ms)]
        cam_frames = frames_in.get(cam, set())
        posed = {p.frame_id for p in items if p.frame_id in cam_frames}
        statuses: dict[str, int] = {}
        for p in inside:
            statuses[p.status] = statuses.get(p.status, 0) + 1
        rows.append(
            {
                "track": track,
                "object": obj,
                "camera": cam,
                "poses": len(inside),
                "pose_rate_hz": round(len(inside) / dur, 2),
                "measured_rate_hz": round(len(measured) / dur, 2),
                "ok_rate_hz": round(sum(p.status == "ok" for p in inside) / dur, 2),
                "latency_ms": percentiles([p.latency_ms for p in inside]),
                "frames_published": len(cam_frames),
                "frames_with_pose": len(posed),
                "frames_skipped": len(cam_frames) - len(posed),
                "statuses": dict(sorted(statuses.items())),
            }
        )
    cameras = [
        {"camera": cam, "frames": len(fids), "frame_rate_hz": round(len(fids) / dur, 2)}
        for cam, fids in sorted(frames_in.items())
        if cam in {c for _, c in tracks.values()}
    ]
    return rows, cameras


#: a GPU worker's status averages over the last 5 s (gpu_worker/service.py)
STATUS_SPAN_S = 5.0


def summarise_workers(statuses: Sequence[tuple[int, object]], window_ns: tuple[int, int]) -> list[dict]:
    """Per GPU worker over the window: device, dtype, mean RoIs/s, requests/s, mean batch size (RoIs), the
    largest batch, mean / max queue depth (from its 1 Hz ``WorkerStatus``). Its figures average over the
    previous :data:`STATUS_SPAN_S` s, so only reports received that long into the window are used (all
    reports in the window when it is shorter); ``requests_counted_per_s`` comes from its request counter."""
    t0, t1 = window_ns
    lo = t0 + int(STATUS_SPAN_S * 1e9) if t1 - t0 > STATUS_SPAN_S * 1e9 + 1.5e9 else t0
    by: dict[str, list] = {}
    counted: dict[str, list[tuple[int, float]]] = {}
    for t, st in statuses:
        if lo <= t <= t1:
            by.setdefault(st.worker, []).append(st)
        if t0 <= t <= t1 and "requests" in st.counters:
            counted.setdefault(st.worker, []).append((t, st.counters["requests"]))
    out = []
    for worker, items in sorted(by.items()):
        out.append(
            {
                "worker": worker,
                "device": items[-1].device,
                "dtype": items[-1].dtype,
                "reports": len(items),
                "rois_per_s": round(float(np.mean([s.rois_per_s for s in items])), 1),
                "requests_per_s": round(float(np.mean([s.requests_per_s for s in items])), 2),
                "mean_batch_rois": round(float(np.mean([s.mean_batch_rois for s in items])), 1),
                "max_batch_rois": int(max(s.max_batch_rois for s in items)),
                "queue_depth_mean": round(float(np.mean([s.queue_depth for s in items])), 2),
                "queue_depth_max": int(max(s.queue_depth for s in items)),
                "requests_counted_per_s": _counter_rate(counted.get(worker, [])),
            }
        )
    return out


def _counter_rate(points: Sequence[tuple[int, float]]) -> float | None:
    """Rate (per s) of a counter from its (wall ns, value) readings (None with fewer than two)."""
    if len(points) < 2 or points[-1][0] <= points[0][0]:
        return None
    return round((points[-1][1] - points[0][1]) / ((points[-1][0] - points[0][0]) / 1e9), 2)


def summarise_processes(samples: dict[str, list[tuple[int, float, float]]], window_ns: tuple[int, int]) -> list[dict]:
    """Per process over the window: CPU % of one core (mean, max), resident memory MiB (first, last, max)."""
    t0, t1 = window_ns
    out = []
    for name, items in sorted(samples.items()):
        inside = [x for x in items if t0 <= x[0] <= t1]
        if not inside:
            continue
        cpu = [x[1] for x in inside]
        rss = [x[2] for x in inside]
        out.append(
            {
                "process": name,
                "samples": len(inside),
                "cpu_percent_mean": round(float(np.mean(cpu)), 1),
                "cpu_percent_max": round(float(np.max(cpu)), 1),
                "rss_mib_first": round(rss[0], 1),
                "rss_mib_last": round(rss[-1], 1),
                "rss_mib_max": round(float(np.max(rss)), 1),
            }
        )
    return out


#: soak limits (issue 8): resident memory may grow less than this from the first to the last period
SOAK_MAX_RSS_GROWTH = 0.10
#: latency p99 of the last period may exceed the first period's by this factor, or by SOAK_P99_SLACK_MS
SOAK_MAX_P99_RATIO = 1.25
SOAK_P99_SLACK_MS = 10.0
#: the GPU worker's mean queue depth may grow by at most this many requests from the first to the last period
SOAK_MAX_QUEUE_GROWTH = 1.0


def summarise_stability(
    poses: Sequence[PoseRecord],
    statuses: Sequence[tuple[int, object]],
    samples: dict[str, list[tuple[int, float, float]]],
    tracks: Sequence[str],
    window_ns: tuple[int, int],
    period_s: float = 60.0,
    machine: Sequence[tuple[int, float, float]] = (),
    memory_exempt: Sequence[str] = ("load",),
) -> dict | None:
    """A soak's timeline: the window cut into whole ``period_s`` periods, each with the latency p50 / p99 of
    all ``tracks``' poses, the pose rate per track, the GPU workers' mean / max queue depth, every process's
    median resident memory (MiB) and mean CPU (% of one core), and the machine's CPU and stolen CPU (%, from
    ``machine`` samples ``(wall ns, cpu %, steal %)``); and whether the run was stable, comparing the first
    period with the last: resident memory growth < :data:`SOAK_MAX_RSS_GROWTH` per process (except
    ``memory_exempt``: the load command itself keeps every pose for its report), p99 no more than
    :data:`SOAK_MAX_P99_RATIO` × the first (or :data:`SOAK_P99_SLACK_MS` above it), mean queue depth grown by
    ≤ :data:`SOAK_MAX_QUEUE_GROWTH`. None when the window holds fewer than two periods."""
    t0, t1 = window_ns
    n = int((t1 - t0) // int(period_s * 1e9))
    if n < 2:
        return None
    step = int(period_s * 1e9)
    wanted = set(tracks)
    periods = []
    for k in range(n):
        a, b = t0 + k * step, t0 + (k + 1) * step
        inside_poses = [p for p in poses if a <= p.publish_ns < b and p.track in wanted]
        lat = [p.latency_ms for p in inside_poses]
        encode = [p.encode_ms for p in inside_poses if np.isfinite(p.encode_ms)]
        queue = [st.queue_depth for t, st in statuses if a <= t < b]
        rss, cpu = {}, {}
        for name, items in samples.items():
            inside = [x for x in items if a <= x[0] < b]
            if inside:
                rss[name] = round(float(np.median([x[2] for x in inside])), 1)
                cpu[name] = round(float(np.mean([x[1] for x in inside])), 1)
        mach = [m for m in machine if a <= m[0] < b]
        periods.append({
            "start_s": round(k * period_s, 1),
            "latency_ms": percentiles(lat),
            "worker_encode_ms_median": round(float(np.median(encode)), 2) if encode else None,
            "pose_rate_hz_per_track": round(len(lat) / period_s / max(1, len(wanted)), 2),
            "queue_depth_mean": round(float(np.mean(queue)), 2) if queue else None,
            "queue_depth_max": int(max(queue)) if queue else None,
            "rss_mib": dict(sorted(rss.items())),
            "cpu_percent": dict(sorted(cpu.items())),
            "machine_cpu_percent": round(float(np.mean([m[1] for m in mach])), 1) if mach else None,
            "machine_steal_percent": round(float(np.mean([m[2] for m in mach])), 1) if mach else None,
        })
    first, last = periods[0], periods[-1]
    reasons = []
    growth = {}
    for name, r0 in first["rss_mib"].items():
        r1 = last["rss_mib"].get(name)
        if r1 is None or r0 <= 0:
            continue
        growth[name] = round(100.0 * (r1 / r0 - 1.0), 1)
        if r1 / r0 - 1.0 >= SOAK_MAX_RSS_GROWTH and name not in memory_exempt:
            reasons.append(f"{name}: resident memory grew {growth[name]} % ({r0} -> {r1} MiB)")
    p0, p1 = first["latency_ms"]["p99"], last["latency_ms"]["p99"]
    if p0 is None or p1 is None:
        reasons.append("no poses in the first or the last period")
    elif p1 > max(SOAK_MAX_P99_RATIO * p0, p0 + SOAK_P99_SLACK_MS):
        e0, e1 = first["worker_encode_ms_median"], last["worker_encode_ms_median"]
        hint = f" (the worker's encode time went from {e0} to {e1} ms for the same work)" if e0 and e1 else ""
        reasons.append(f"latency p99 rose from {p0} to {p1} ms{hint}")
    q0, q1 = first["queue_depth_mean"], last["queue_depth_mean"]
    if q0 is not None and q1 is not None and q1 - q0 > SOAK_MAX_QUEUE_GROWTH:
        reasons.append(f"GPU worker queue depth grew from {q0} to {q1}")
    return {
        "period_s": period_s,
        "stable": not reasons,
        "why_not": reasons,
        "rss_growth_percent": dict(sorted(growth.items())),
        "latency_p99_first_last_ms": [p0, p1],
        "worker_encode_ms_first_last": [first["worker_encode_ms_median"], last["worker_encode_ms_median"]],
        "queue_depth_mean_first_last": [q0, q1],
        "periods": periods,
    }


def verdict(rows: Sequence[dict], criteria: Criteria) -> tuple[bool, list[str]]:
    """Whether every track held the criteria, and why not (one reason per failing track)."""
    reasons = []
    for r in rows:
        p99 = r["latency_ms"]["p99"]
        if r["measured_rate_hz"] < criteria.min_rate_hz:
            reasons.append(f"{r['track']}: {r['measured_rate_hz']} Hz < {criteria.min_rate_hz:.2f} Hz")
        if p99 is None or p99 > criteria.max_p99_ms:
            reasons.append(f"{r['track']}: latency p99 {p99} ms > {criteria.max_p99_ms:g} ms")
    return (not reasons and bool(rows)), reasons


# -------------------------------------------------------------------------------------------------------------
# Running
