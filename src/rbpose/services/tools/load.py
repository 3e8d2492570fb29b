"""``rbpose load``: a load test. C synthetic cameras × O objects each (C×O tracks) against a deployment, for a
set time, reported as one JSON object on stdout (and ``--json-out FILE``).

Load: ``C`` camera processes (``rbpose camera --source synthetic --loop`` over a short prerendered sequence of
``O`` shipped objects, cycled when ``O`` exceeds the number of shipped models) and one track per object, started
from the camera's first-frame ground-truth pose. The deployment (a GPU worker and ``--filters K`` filter
workers) is started here (``--spawn``, the default when no connection flag is given) or is the running one the
connection flags reach. Cameras wait for this command's ``alive/launcher/<id>`` token, declared once every
track is hosted, so tracking starts with the first frame.

Measured over ``--duration`` s after the tracks' first poses and a ``--warmup``: per track the pose rate
(all poses and measured ones, i.e. not ``stale``), latency p50 / p99 / max (``PoseEstimate.latency_ms["total"]``
= frame published -> pose published), frames the camera published vs frames that got a pose (skipped frames),
poses by status; per camera its achieved frame rate; per GPU worker its ``WorkerStatus`` (RoIs/s, batch sizes,
queue depth); per process CPU (% of one core) and resident memory (psutil, 1 Hz).

Soak: a run of two or more ``--stability-period`` s (default 60; e.g. ``--duration 600``) also reports a
timeline per period and whether it was stable from the first period to the last (``stability``: resident
memory growth < 10 % per process, latency p99 not risen, GPU worker queue not grown; see
:func:`summarise_stability`).

``--sweep`` runs C×O configurations by growing track count (1×1, 1×2, 2×1, 1×3, 3×1, 1×4, 2×2, ...) until one
fails to hold ``--target-hz`` per track (within ``--rate-tolerance``) with p99 ≤ ``--max-p99-ms``, and reports
the largest that held. ``--particles-sweep 50,100,200`` repeats one configuration (the largest held after a
sweep) with each particle count (a per-track filter parameter, so one deployment serves every run).

By default the objects stand still: the looped sequence restarts every ``--frames`` frames, and a moving object
would jump back at each restart, so the filters would spend the test re-acquiring (global searches), which is
a different load. ``--translation-speed`` / ``--rotation-speed`` make them move.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import BusConfig, add_bus_arguments, bus_config_from_args
from rbpose.common.paths import shipped_model_folders
from rbpose.proto import keys
from rbpose.services.launcher import ProcessGroup, bus_env, free_port

log = logging.getLogger("rbpose.load")

#: track statuses that come from a scoring reply (``stale`` is a prediction published instead of one)
MEASURED_STATUSES = ("initialising", "ok", "lost")


class LoadError(ValueError):
    """A load test that cannot run as asked (bad arguments, a service that failed or never answered)."""


# -------------------------------------------------------------------------------------------------------------
# What one run is


@dataclass(frozen=True)
class LoadConfig:
    """One load configuration: ``cameras`` synthetic cameras, each showing ``objects`` (names, one track each),
    publishing at ``fps`` Hz images of ``width`` × ``height`` px looping over ``frames`` prerendered frames;
    measured for ``duration_s`` s after ``warmup_s`` s. ``particles`` None: the deployment's default."""

    cameras: int
    objects: tuple[str, ...]
    fps: float = 15.0
    duration_s: float = 10.0
    warmup_s: float = 3.0
    particles: int | None = None
    width: int = 640
    height: int = 480
    frames: int = 60
    translation_speed: float = 0.0
    rotation_speed_deg: float = 0.0
    stability_period_s: float = 60.0  # a soak's timeline period (reported when the run lasts two or more)

    def __post_init__(self) -> None:
        if self.cameras < 1:
            raise LoadError(f"--cameras must be >= 1, got {self.cameras}")
        if not self.objects:
            raise LoadError("--objects must be >= 1")
        if not self.fps > 0:
            raise LoadError(f"--fps must be > 0, got {self.fps}")
        if not self.stability_period_s > 0:
            raise LoadError(f"--stability-period must be > 0 s, got {self.stability_period_s}")
        if not self.duration_s > 0:
            raise LoadError(f"--duration must be > 0 s, got {self.duration_s}")
        if self.warmup_s < 0:
            raise LoadError(f"--warmup must be >= 0 s, got {self.warmup_s}")
        if self.particles is not None and self.particles < 1:
            raise LoadError(f"--particles must be >= 1, got {self.particles}")
        if self.width < 64 or self.height < 64:
            raise LoadError(f"--width/--height must be at least 64 px, got {self.width}x{self.height}")
        if self.frames < 1:
            raise LoadError(f"--frames must be >= 1, got {self.frames}")
        if self.translation_speed < 0 or self.rotation_speed_deg < 0:
            raise LoadError("--translation-speed and --rotation-speed must be >= 0")

    @property
    def tracks(self) -> int:
        return self.cameras * len(self.objects)

    def label(self) -> str:
        return f"{self.cameras}x{len(self.objects)}"


@dataclass(frozen=True)
class Criteria:
    """When a configuration holds: every track publishes measured (non-stale) poses at no less than
    ``target_hz × (1 - rate_tolerance)`` and its latency p99 is at most ``max_p99_ms``."""

    target_hz: float = 15.0
    rate_tolerance: float = 0.05
    max_p99_ms: float = 150.0

    @property
    def min_rate_hz(self) -> float:
        return self.target_hz * (1.0 - self.rate_tolerance)

    def to_json(self) -> dict:
        return {
            "target_hz": self.target_hz,
            "min_rate_hz": round(self.min_rate_hz, 3),
            "rate": "measured (non-stale) poses per second, every track",
            "max_p99_ms": self.max_p99_ms,
        }


def object_cycle(n_objects: int, names: Sequence[str]) -> tuple[str, ...]:
    """``n_objects`` names taken from ``names`` in order, cycling when there are fewer names."""
    if n_objects < 1:
        raise LoadError(f"--objects must be >= 1, got {n_objects}")
    if not names:
        raise LoadError("no objects to track: no shipped model folders (models/*/ with codebook.npz)")
    return tuple(names[i % len(names)] for i in range(n_objects))


def resolve_object_names(requested: str | None, shipped: Sequence[str]) -> list[str]:
    """The object names to cycle through: ``requested`` (comma-separated, each a shipped model) or all shipped
    ones. Raises :class:`LoadError` naming an unknown object."""
    if not requested:
        if not shipped:
            raise LoadError("no shipped model folders found (models/*/ with codebook.npz): train one first")
        return list(shipped)
    names = [n.strip() for n in requested.split(",") if n.strip()]
    if not names:
        raise LoadError(f"--object-names is empty: {requested!r}")
    for n in names:
        if n not in shipped:
            raise LoadError(f"unknown object {n!r}: no shipped model; shipped models: {', '.join(shipped) or 'none'}")
    return names


def sweep_shapes(max_tracks: int = 16, max_cameras: int = 4) -> list[tuple[int, int]]:
    """(cameras, objects) pairs by growing track count, fewer cameras first within a count:
    1×1, 1×2, 2×1, 1×3, 3×1, 1×4, 2×2, 4×1, ... up to ``max_tracks`` tracks and ``max_cameras`` cameras."""
    out = []
    for n in range(1, max_tracks + 1):
        pairs = [(c, n // c) for c in range(1, min(n, max_cameras) + 1) if n % c == 0]
        out += pairs
    return out


# -------------------------------------------------------------------------------------------------------------
# Recording what the bus carries (Zenoh callbacks only append)


@dataclass
class PoseRecord:
    """One pose as received: track, camera, frame_id, publish_ns (wall ns), latency_ms total, status, and the
    GPU worker's encode time for the batch it was part of (ms; NaN for a pose without a reply): the same work
    taking longer means a slower machine, not a slower pipeline."""

    track: str
    camera: str
    frame_id: int
    publish_ns: int
    latency_ms: float
    status: str
    encode_ms: float = float("nan")


@dataclass
class Recorder:
    """Poses, frame notices and worker statuses received on one session (thread-safe lists)."""

    poses: list[PoseRecord] = field(default_factory=list)
    frames: list[tuple[str, int, int]] = field(default_factory=list)  # (camera, frame_id, publish_ns)
    statuses: list[tuple[int, object]] = field(default_factory=list)  # (receive wall ns, WorkerStatus)
    bad: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    _subs: list = field(default_factory=list)

    def attach(self, s) -> Recorder:
        from rbpose.proto import FrameInfo, PoseEstimate, ProtocolError, WorkerStatus

        def listener(cls, into: list, record):
            """A callback decoding ``cls`` messages and appending ``record(message)`` to ``into`` (bad ones
            counted)."""

            def on_sample(sample) -> None:
                try:
                    msg = cls.decode(sample.payload.to_bytes())
                except ProtocolError:
                    self.bad += 1
                    return
                item = record(msg)
                with self.lock:
                    into.append(item)

            return on_sample

        def pose_record(p) -> PoseRecord:
            return PoseRecord(p.track, p.camera, p.frame_id, p.publish_ns, p.latency_ms.get("total", float("nan")),
                              p.status, p.latency_ms.get("worker_encode", float("nan")))

        self._subs = [
            s.declare_subscriber(keys.ALL_POSES, listener(PoseEstimate, self.poses, pose_record)),
            s.declare_subscriber(keys.ALL_FRAME_INFOS,
                                 listener(FrameInfo, self.frames, lambda f: (f.camera, f.frame_id, f.publish_ns))),
            s.declare_subscriber(keys.ALL_WORKER_STATUS,
                                 listener(WorkerStatus, self.statuses, lambda st: (time.time_ns(), st))),
        ]
        return self

    def tracks_with_poses(self, tracks: Sequence[str]) -> set[str]:
        wanted = set(tracks)
        with self.lock:
            return {p.track for p in self.poses if p.track in wanted}

    def snapshot(self) -> tuple[list[PoseRecord], list[tuple[str, int, int]], list[tuple[int, object]]]:
        with self.lock:
            return list(self.poses), list(self.frames), list(self.statuses)

    def clear(self) -> None:
        with self.lock:
            self.poses.clear()
            self.frames.clear()
            self.statuses.clear()

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subs = []


class ProcessSampler:
    """Samples CPU (% of one core) and resident memory (MiB) of named processes once per ``period_s`` in a
    thread: ``samples[name] = [(wall ns, cpu %, rss MiB)]``; also the whole machine's CPU % (of all cores) and
    the CPU time stolen by the hypervisor (%; 0 where the kernel does not report it):
    ``machine = [(wall ns, cpu %, steal %)]``."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._procs: dict[str, object] = {}
        self.samples: dict[str, list[tuple[int, float, float]]] = {}
        self.machine: list[tuple[int, float, float]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="load-sampler", daemon=True)

    def watch(self, name: str, pid: int) -> None:
        """Sample process ``pid`` under ``name`` from now on (a process that is gone is skipped)."""
        import psutil

        try:
            p = psutil.Process(pid)
            p.cpu_percent(None)  # primes the counter: the next call measures from here
        except psutil.Error:
            return
        with self._lock:
            self._procs[name] = p

    def unwatch(self, name: str) -> None:
        with self._lock:
            self._procs.pop(name, None)

    def start(self) -> ProcessSampler:
        import psutil

        psutil.cpu_percent(None)
        psutil.cpu_times_percent(None)
        self._thread.start()
        return self

    def _loop(self) -> None:
        import psutil

        while not self._stop.wait(self.period_s):
            now = time.time_ns()
            with self._lock:
                procs = list(self._procs.items())
            for name, p in procs:
                try:
                    with p.oneshot():
                        cpu, rss = p.cpu_percent(None), p.memory_info().rss / 2**20
                except psutil.Error:
                    continue
                self.samples.setdefault(name, []).append((now, cpu, rss))
            steal = getattr(psutil.cpu_times_percent(None), "steal", 0.0)
            self.machine.append((now, psutil.cpu_percent(None), float(steal)))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2 * self.period_s + 1)


def local_rbpose_processes(exclude: set[int]) -> dict[str, int]:
    """``{role:pid: pid}`` of the rbpose service processes on this machine (``rbpose <service>`` or
    ``python -m rbpose.services.cli <service>``), other than the pids in ``exclude``."""
    import psutil

    services = {"gpu-worker", "filter-worker", "router", "up", "camera", "watch", "view", "demo"}
    out = {}
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            cmd = p.info["cmdline"] or []
        except psutil.Error:
            continue
        if p.info["pid"] in exclude or not any("rbpose" in c for c in cmd[:3]):
            continue
        role = next((c for c in cmd[1:] if c in services), None)
        if role is not None:
            out[f"{role}:{p.info['pid']}"] = p.info["pid"]
    return out


# -------------------------------------------------------------------------------------------------------------
# Summaries (pure functions over what was recorded)


def _percentiles(values: Sequence[float]) -> dict:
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
    ``measured_rate_hz`` only those from a scoring reply (not ``stale``); ``frames_published`` are its camera's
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
        measured = [p for p in inside if p.status in MEASURED_STATUSES]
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
                "latency_ms": _percentiles([p.latency_ms for p in inside]),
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
            "latency_ms": _percentiles(lat),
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


@dataclass
class Deployment:
    """Where the load goes: the hub session, connection flags for the cameras, the process group the cameras
    (and, when ``spawned``, the services) run in."""

    hub: object
    camera_bus_flags: list[str]
    group: ProcessGroup
    spawned: bool
    services: list[str] = field(default_factory=list)  # names of the spawned services in ``group``
    where: str = "on a private loopback bus"  # how the hub reaches the deployment (for error messages)
    #: start of every camera and track id of this invocation (ids new to a long-running deployment)
    prefix: str = field(default_factory=lambda: f"load{os.getpid()}")


def _camera_args(cfg: LoadConfig, camera: str, seed: int) -> list[str]:
    return [
        "camera",
        "--source",
        "synthetic",
        "--camera",
        camera,
        "--objects",
        ",".join(cfg.objects),
        "--frames",
        str(cfg.frames),
        "--fps",
        f"{cfg.fps:g}",
        "--seed",
        str(seed),
        "--width",
        str(cfg.width),
        "--height",
        str(cfg.height),
        "--translation-speed",
        f"{cfg.translation_speed:g}",
        "--rotation-speed",
        f"{cfg.rotation_speed_deg:g}",
        "--loop",
        "--wait-roles",
        "launcher",
    ]


def _scene_namespace(cfg: LoadConfig, seed: int) -> argparse.Namespace:
    """The camera's own arguments (so :func:`rbpose.services.camera.synthetic_config_from_args` builds the
    same scene configuration as the camera process does)."""
    return argparse.Namespace(
        width=cfg.width,
        height=cfg.height,
        fps=cfg.fps,
        occlusion_start=None,
        occlusion_frames=0,
        translation_speed=cfg.translation_speed,
        rotation_speed=cfg.rotation_speed_deg,
        objects=",".join(cfg.objects),
        frames=cfg.frames,
        seed=seed,
    )


def _camera_id(tag: str, index: int) -> str:
    """A camera id new to the deployment for each run (``tag`` is unique per run and invocation): a camera's
    frame ids restart at 0, and workers and filters drop frames older than the latest they saw of an id."""
    return f"{tag}-cam{index}"


def first_poses(cfg: LoadConfig, seed: int) -> list[np.ndarray]:
    """Ground-truth ``T_cam_obj`` (4, 4) of the camera's objects in its first frame (no rendering)."""
    from rbpose.scene.synth import SyntheticScene
    from rbpose.services.camera import synthetic_config_from_args

    ns = _scene_namespace(cfg, seed)
    scene = SyntheticScene(list(cfg.objects), cfg.frames, seed=seed, config=synthetic_config_from_args(ns))
    try:
        return scene.poses(0)
    finally:
        scene.close()


def run_config(dep: Deployment, cfg: LoadConfig, criteria: Criteria, tag: str, stop: StopFlag,
               start_timeout_s: float = 120.0) -> dict:
    """Run one configuration on the deployment and return its report (see the module docstring)."""
    from rbpose.client import NotReachableError, TrackerClient

    group = dep.group
    recorder = Recorder().attach(dep.hub)
    sampler = ProcessSampler().start()
    camera_names: list[str] = []
    track_info: dict[str, tuple[str, str]] = {}
    client = TrackerClient(session=dep.hub)
    token = None
    t_begin = time.monotonic()
    try:
        end = time.monotonic() + start_timeout_s
        while not (client.workers() and client.filters()):
            _check(group, stop, dep.services)
            if time.monotonic() > end:
                missing = [n for n, ids in (("GPU worker", client.workers()), ("filter worker", client.filters()))
                           if not ids]
                raise LoadError(
                    f"no {' and no '.join(missing)} reachable within {start_timeout_s:g} s ({dep.where}): start the "
                    "deployment (`rbpose up`, or gpu-worker and filter-worker) or fix the connection flags, or "
                    "use --spawn"
                )
            time.sleep(0.1)
        for i in range(cfg.cameras):
            cam = _camera_id(tag, i)
            name = cam
            proc = group.start(name, [*_camera_args(cfg, cam, seed=i), *dep.camera_bus_flags])
            sampler.watch(name, proc.pid)
            camera_names.append(name)
        services = {n: group.procs[n].pid for n in dep.services if group.alive(n)}
        if not dep.spawned:
            own = {os.getpid(), *(p.pid for p in group.procs.values())}
            services.update(local_rbpose_processes(own))
        for name, pid in services.items():
            sampler.watch(name, pid)
        sampler.watch("load", os.getpid())
        watched = [*dep.services, *camera_names]
        params = {"n_particles": cfg.particles} if cfg.particles else None
        for i in range(cfg.cameras):
            cam = _camera_id(tag, i)
            for j, (obj, T) in enumerate(zip(cfg.objects, first_poses(cfg, seed=i), strict=True)):
                track = f"{tag}-c{i}-o{j}"
                client.start(track, obj, cam, pose=T, image_size=(cfg.width, cfg.height), params=params)
                track_info[track] = (obj, cam)
        for track in track_info:
            try:
                client.wait_track(track, timeout=max(5.0, start_timeout_s - (time.monotonic() - t_begin)))
            except NotReachableError as exc:
                raise LoadError(str(exc)) from None
        token = dep.hub.liveliness().declare_token(keys.alive("launcher", tag))
        # Wait for every track's first pose (cameras prerender first), then the warm-up.
        end = time.monotonic() + start_timeout_s
        while len(recorder.tracks_with_poses(list(track_info))) < len(track_info):
            _check(group, stop, watched)
            if time.monotonic() > end:
                missing = sorted(set(track_info) - recorder.tracks_with_poses(list(track_info)))
                raise LoadError(f"no pose within {start_timeout_s:.0f} s from tracks {', '.join(missing)}")
            time.sleep(0.1)
        t_first = time.monotonic()
        _sleep(cfg.warmup_s, group, stop, watched)
        t0 = time.time_ns()
        _sleep(cfg.duration_s, group, stop, watched)
        t1 = time.time_ns()
        time.sleep(0.5)  # poses of the window's last frames
        poses, frames, statuses = recorder.snapshot()
    finally:
        for track in track_info:
            try:
                client.stop(track)
            except Exception:
                pass
        if token is not None:
            token.undeclare()
        for name in camera_names:
            group.stop(name, grace_s=3.0)
        sampler.close()
        recorder.close()
        client.close()
    window = (t0, t1)
    rows, cams = summarise_tracks(poses, frames, track_info, window)
    held, reasons = verdict(rows, criteria)
    procs = summarise_processes(sampler.samples, window)
    service_cpu = sum(p["cpu_percent_mean"] for p in procs if p["process"] in services
                      and not p["process"].startswith("camera:"))
    total_poses = sum(r["poses"] for r in rows)
    rates = [r["measured_rate_hz"] for r in rows]
    p99s = [r["latency_ms"]["p99"] for r in rows if r["latency_ms"]["p99"] is not None]
    machine = [c for t, c, _ in sampler.machine if t0 <= t <= t1]
    return {
        "config": cfg.label(),
        "cameras": cfg.cameras,
        "objects_per_camera": len(cfg.objects),
        "objects": list(cfg.objects),
        "tracks": cfg.tracks,
        "fps": cfg.fps,
        "particles": cfg.particles,
        "image": [cfg.width, cfg.height],
        "duration_s": round((t1 - t0) / 1e9, 2),
        "warmup_s": cfg.warmup_s,
        "startup_s": round(t_first - t_begin, 1),
        "held": held,
        "why_not": reasons,
        "bad_messages": recorder.bad,
        "summary": {
            "measured_rate_hz_min": min(rates) if rates else 0.0,
            "measured_rate_hz_mean": round(float(np.mean(rates)), 2) if rates else 0.0,
            "latency_ms_p99_max": max(p99s) if p99s else None,
            "latency_ms_all": _percentiles([p.latency_ms for p in poses if t0 <= p.publish_ns <= t1
                                            and p.track in track_info]),
            "poses_per_s": round(total_poses / ((t1 - t0) / 1e9), 2),
            "frames_skipped_fraction": round(
                sum(r["frames_skipped"] for r in rows) / max(1, sum(r["frames_published"] for r in rows)), 3
            ),
            "service_cpu_percent": round(service_cpu, 1),
            "service_cpu_ms_per_pose": round(service_cpu * 10.0 / max(1e-9, total_poses / ((t1 - t0) / 1e9)), 2)
            if total_poses
            else None,
            "machine_cpu_percent_mean": round(float(np.mean(machine)), 1) if machine else None,
        },
        "per_track": rows,
        "per_camera": cams,
        "workers": summarise_workers(statuses, window),
        "processes": procs,
        "stability": summarise_stability(poses, statuses, sampler.samples, list(track_info), window,
                                         cfg.stability_period_s, sampler.machine),
    }


class _Stopped(Exception):
    pass


def _check(group: ProcessGroup, stop: StopFlag, names: Sequence[str]) -> None:
    """Raise if stopped (Ctrl-C) or if one of the children ``names`` exited with an error."""
    if stop.is_set():
        raise _Stopped()
    failed = [n for n in group.failed() if n in names]
    if failed:
        raise LoadError(f"process(es) {', '.join(failed)} exited with an error (see their output above)")


def _sleep(seconds: float, group: ProcessGroup, stop: StopFlag, names: Sequence[str]) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        _check(group, stop, names)
        time.sleep(min(0.1, max(0.0, end - time.monotonic())))


# -------------------------------------------------------------------------------------------------------------
# The command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--cameras", type=int, default=1, help="synthetic cameras C (default 1)")
    parser.add_argument("--objects", type=int, default=1, help="objects (tracks) per camera O (default 1)")
    parser.add_argument("--object-names", help="comma-separated shipped objects to cycle through (default: all)")
    parser.add_argument("--fps", type=float, default=15.0, help="camera frame rate (default 15)")
    parser.add_argument("--duration", type=float, default=10.0, help="measured seconds per run (default 10)")
    parser.add_argument("--stability-period", type=float, default=60.0,
                        help="soak timeline period in s: runs lasting two or more get a first-vs-last "
                             "comparison of memory, latency p99 and queue depth (default 60)")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds after the first poses (default 3)")
    parser.add_argument("--particles", type=int, help="particles per track (default: the filters' default, 100)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--frames", type=int, default=60, help="prerendered frames each camera loops over (60)")
    parser.add_argument("--translation-speed", type=float, default=0.0, help="object speed m/s (default 0)")
    parser.add_argument("--rotation-speed", type=float, default=0.0, help="object rotation deg/s (default 0)")
    parser.add_argument("--spawn", action="store_true",
                        help="start the GPU worker and filter workers here (default without connection flags)")
    parser.add_argument("--filters", type=int, default=1, help="filter workers to spawn K (default 1)")
    parser.add_argument("--gpu-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for the spawned gpu-worker (repeatable), e.g. --gpu-arg=--threads=2")
    parser.add_argument("--sweep", action="store_true", help="grow C x O until a configuration fails")
    parser.add_argument("--sweep-max-tracks", type=int, default=16, help="largest track count tried (16)")
    parser.add_argument("--sweep-max-cameras", type=int, default=4, help="most cameras tried (4)")
    parser.add_argument("--particles-sweep", help="comma-separated particle counts, e.g. 50,100,200")
    parser.add_argument("--target-hz", type=float, default=15.0, help="pose rate a track must hold (15)")
    parser.add_argument("--rate-tolerance", type=float, default=0.05, help="allowed rate shortfall (0.05)")
    parser.add_argument("--max-p99-ms", type=float, default=150.0, help="latency p99 a track must hold (150)")
    parser.add_argument("--start-timeout", type=float, default=120.0, help="seconds to wait for services/poses")
    parser.add_argument("--json-out", metavar="FILE", help="also write the report here")
    parser.add_argument("--log-dir", help="folder for the spawned processes' logs (default: none)")
    parser.add_argument("--quiet", action="store_true", help="do not echo the children's output to stderr")


def _connect_flags(args: argparse.Namespace) -> list[str]:
    """Connection flags for the camera processes (the same bus as this command; never its listen endpoint)."""
    out: list[str] = []
    if args.config:
        out += ["--config", args.config]
    if args.mode:
        out += ["--mode", args.mode]
    for ep in args.connect or []:
        out += ["--connect", ep]
    if args.multicast is not None:
        out.append("--multicast" if args.multicast else "--no-multicast")
    if args.shared_memory is not None:
        out.append("--shm" if args.shared_memory else "--no-shm")
    return out


def _particle_counts(text: str | None) -> list[int]:
    if not text:
        return []
    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise LoadError(f"--particles-sweep must be comma-separated integers, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise LoadError(f"--particles-sweep needs positive particle counts, got {text!r}")
    return counts


def _machine() -> dict:
    import psutil

    return {
        "cpus": os.cpu_count(),
        "cpu": platform.processor() or platform.machine(),
        "memory_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "load_average_at_start": [round(v, 2) for v in os.getloadavg()],
        "python": platform.python_version(),
    }


def run(args: argparse.Namespace) -> int:
    shipped = list(shipped_model_folders())
    names = resolve_object_names(args.object_names, shipped)
    if args.filters < 1:
        raise LoadError(f"--filters must be >= 1, got {args.filters}")
    if not (0 <= args.rate_tolerance < 1) or args.target_hz <= 0 or args.max_p99_ms <= 0:
        raise LoadError("--target-hz and --max-p99-ms must be > 0, --rate-tolerance in [0, 1)")
    connecting = bool(args.connect or args.config or args.mode)
    if args.spawn and connecting:
        raise LoadError("--spawn starts its own deployment: drop the connection flags (or --spawn)")
    spawn = not connecting
    base = LoadConfig(
        cameras=args.cameras,
        objects=object_cycle(args.objects, names),
        fps=args.fps,
        duration_s=args.duration,
        warmup_s=args.warmup,
        particles=args.particles,
        width=args.width,
        height=args.height,
        frames=args.frames,
        translation_speed=args.translation_speed,
        rotation_speed_deg=args.rotation_speed,
        stability_period_s=args.stability_period,
    )
    particle_counts = _particle_counts(args.particles_sweep)
    criteria = Criteria(args.target_hz, args.rate_tolerance, args.max_p99_ms)
    if args.sweep and args.sweep_max_tracks < 1:
        raise LoadError(f"--sweep-max-tracks must be >= 1, got {args.sweep_max_tracks}")

    stop = StopFlag()
    t_start = time.monotonic()
    report: dict = {
        "command": "rbpose load " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["load"] else sys.argv[1:]),
        "deployment": "spawned" if spawn else "connected",
        "machine": _machine(),
        "criteria": criteria.to_json(),
    }
    log_dir = Path(args.log_dir) if args.log_dir else None
    if spawn:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        env = bus_env(endpoint)
        hub_cfg = BusConfig(mode="peer", listen=(endpoint,), connect=(), multicast=False)
        cam_flags: list[str] = []
    else:
        env = dict(os.environ)
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        env["PYTHONUNBUFFERED"] = "1"
        hub_cfg = bus_config_from_args(args)
        cam_flags = _connect_flags(args)
    status = 0
    try:
        with session(hub_cfg) as hub, ProcessGroup(env, log_dir, echo=not args.quiet) as group:
            dep = Deployment(hub, cam_flags, group, spawn)
            if not spawn:
                dep.where = f"Zenoh {hub_cfg.mode} connecting to {', '.join(hub_cfg.connect) or 'nothing'}"
            if spawn:
                folders = shipped_model_folders()
                models = [a for n in dict.fromkeys(names) for a in ("--model", str(folders[n]))]
                group.start("gpu", ["gpu-worker", "--id", "gpu0", *models, *args.gpu_arg])
                dep.services.append("gpu")
                for k in range(args.filters):
                    extra = ["--particles", str(args.particles)] if args.particles else []
                    group.start(f"filter{k}", ["filter-worker", "--id", f"filter{k}", "--seed", str(k), *extra])
                    dep.services.append(f"filter{k}")
            try:
                if args.sweep:
                    report.update(_sweep(dep, base, names, criteria, stop, args))
                    best = report.get("largest_held")
                    if particle_counts and best:
                        shape = replace(base, cameras=best["cameras"],
                                        objects=object_cycle(best["objects_per_camera"], names))
                        report["particles_sweep"] = _particles_sweep(dep, shape, particle_counts, criteria, stop,
                                                                     args)
                elif particle_counts:
                    report["particles_sweep"] = _particles_sweep(dep, base, particle_counts, criteria, stop, args)
                else:
                    report.update(run_config(dep, base, criteria, f"{dep.prefix}-r0", stop, args.start_timeout))
            except _Stopped:
                report["interrupted"] = True
                status = 130
    except LoadError as exc:
        report["error"] = str(exc)
        _emit(report, args)
        raise
    report["wall_s"] = round(time.monotonic() - t_start, 1)
    _emit(report, args)
    return status


def _emit(report: dict, args: argparse.Namespace) -> None:
    text = json.dumps(report, indent=2)
    print(text, flush=True)
    if args.json_out:
        Path(args.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json_out).write_text(text + "\n")


def _brief(r: dict) -> dict:
    keep = ("config", "cameras", "objects_per_camera", "tracks", "particles", "held", "why_not", "summary")
    out = {k: r[k] for k in keep}
    out["workers"] = [{k: w[k] for k in ("worker", "rois_per_s", "mean_batch_rois", "queue_depth_max",
                                         "requests_counted_per_s")}
                      for w in r["workers"]]
    out["processes"] = {p["process"]: {"cpu": p["cpu_percent_mean"], "rss_mib": p["rss_mib_max"]}
                        for p in r["processes"]}
    out["per_track"] = {t["track"]: {"hz": t["measured_rate_hz"], "p50": t["latency_ms"]["p50"],
                                     "p99": t["latency_ms"]["p99"], "skipped": t["frames_skipped"]}
                        for t in r["per_track"]}
    return out


def _sweep(dep: Deployment, base: LoadConfig, names: list[str], criteria: Criteria, stop: StopFlag,
           args: argparse.Namespace) -> dict:
    results, largest = [], None
    for k, (c, o) in enumerate(sweep_shapes(args.sweep_max_tracks, args.sweep_max_cameras)):
        cfg = replace(base, cameras=c, objects=object_cycle(o, names))
        print(f"rbpose load: sweep {cfg.label()} ({cfg.tracks} tracks)", file=sys.stderr, flush=True)
        r = run_config(dep, cfg, criteria, f"{dep.prefix}-r{k}", stop, args.start_timeout)
        results.append(_brief(r))
        print(f"rbpose load: {cfg.label()} {'held' if r['held'] else 'failed'}: {json.dumps(r['summary'])}",
              file=sys.stderr, flush=True)
        if not r["held"]:
            break
        largest = {k2: r[k2] for k2 in ("config", "cameras", "objects_per_camera", "tracks", "summary")}
    return {"sweep": results, "largest_held": largest}


def _particles_sweep(dep: Deployment, cfg: LoadConfig, counts: list[int], criteria: Criteria, stop: StopFlag,
                     args: argparse.Namespace) -> list[dict]:
    out = []
    for k, n in enumerate(counts):
        run_cfg = replace(cfg, particles=n)
        print(f"rbpose load: {run_cfg.label()} with {n} particles", file=sys.stderr, flush=True)
        out.append(_brief(run_config(dep, run_cfg, criteria, f"{dep.prefix}-p{k}", stop, args.start_timeout)))
    return out
