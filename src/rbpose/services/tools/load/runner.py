"""Running one load configuration against a deployment: cameras started, tracks started from the first
frame's ground truth, a warm-up, the measured window, the report."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from rbpose.common.bus import StopFlag
from rbpose.proto import keys
from rbpose.services.launcher import ProcessGroup

from .config import Criteria, LoadConfig, LoadError, camera_args, scene_config
from .recorder import ProcessSampler, Recorder, local_rbpose_processes
from .summary import percentiles, summarise_processes, summarise_stability, summarise_tracks, summarise_workers, verdict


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


def _camera_id(tag: str, index: int) -> str:
    """A camera id new to the deployment for each run (``tag`` is unique per run and invocation): a camera's
    frame ids restart at 0, and workers and filters drop frames older than the latest they saw of an id."""
    return f"{tag}-cam{index}"


def first_poses(cfg: LoadConfig, seed: int) -> list[np.ndarray]:
    """Ground-truth ``T_cam_obj`` (4, 4) of the camera's objects in its first frame (no rendering)."""
    from rbpose.scene.synth import SyntheticScene

    scene = SyntheticScene(list(cfg.objects), cfg.frames, seed=seed, config=scene_config(cfg))
    try:
        return scene.poses(0)
    finally:
        scene.close()


@dataclass
class _Run:
    """What one run started and recorded (closed by :func:`run_config` whatever happens)."""

    recorder: Recorder
    sampler: ProcessSampler
    client: object
    camera_names: list[str] = field(default_factory=list)
    track_info: dict[str, tuple[str, str]] = field(default_factory=dict)  # track -> (object, camera)
    services: dict[str, int] = field(default_factory=dict)  # watched service processes -> pid
    token: object = None


def _wait_for_deployment(dep: Deployment, client, stop: StopFlag, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not (client.workers() and client.filters()):
        _check(dep.group, stop, dep.services)
        if time.monotonic() > end:
            missing = [n for n, ids in (("GPU worker", client.workers()), ("filter worker", client.filters()))
                       if not ids]
            raise LoadError(
                f"no {' and no '.join(missing)} reachable within {timeout_s:g} s ({dep.where}): start the "
                "deployment (`rbpose up`, or gpu-worker and filter-worker) or fix the connection flags, or "
                "use --spawn"
            )
        time.sleep(0.1)


def _start_cameras(dep: Deployment, cfg: LoadConfig, tag: str, run: _Run) -> None:
    for i in range(cfg.cameras):
        cam = _camera_id(tag, i)
        proc = dep.group.start(cam, [*camera_args(cfg, cam, seed=i), *dep.camera_bus_flags])
        run.sampler.watch(cam, proc.pid)
        run.camera_names.append(cam)
    run.services = {n: dep.group.procs[n].pid for n in dep.services if dep.group.alive(n)}
    if not dep.spawned:
        own = {os.getpid(), *(p.pid for p in dep.group.procs.values())}
        run.services.update(local_rbpose_processes(own))
    for name, pid in run.services.items():
        run.sampler.watch(name, pid)
    run.sampler.watch("load", os.getpid())


def _start_tracks(dep: Deployment, cfg: LoadConfig, tag: str, run: _Run, timeout_s: float) -> None:
    from rbpose.client import NotReachableError

    t_begin = time.monotonic()
    params = {"n_particles": cfg.particles} if cfg.particles else None
    for i in range(cfg.cameras):
        cam = _camera_id(tag, i)
        for j, (obj, T) in enumerate(zip(cfg.objects, first_poses(cfg, seed=i), strict=True)):
            track = f"{tag}-c{i}-o{j}"
            run.client.start(track, obj, cam, pose=T, image_size=(cfg.width, cfg.height), params=params)
            run.track_info[track] = (obj, cam)
    for track in run.track_info:
        try:
            run.client.wait_track(track, timeout=max(5.0, timeout_s - (time.monotonic() - t_begin)))
        except NotReachableError as exc:
            raise LoadError(str(exc)) from None
    run.token = dep.hub.liveliness().declare_token(keys.alive("launcher", tag))


def _wait_first_poses(dep: Deployment, run: _Run, stop: StopFlag, watched: Sequence[str], timeout_s: float) -> None:
    """Wait for every track's first pose (cameras prerender first)."""
    tracks = list(run.track_info)
    end = time.monotonic() + timeout_s
    while len(run.recorder.tracks_with_poses(tracks)) < len(tracks):
        _check(dep.group, stop, watched)
        if time.monotonic() > end:
            missing = sorted(set(tracks) - run.recorder.tracks_with_poses(tracks))
            raise LoadError(f"no pose within {timeout_s:.0f} s from tracks {', '.join(missing)}")
        time.sleep(0.1)


def _close(dep: Deployment, run: _Run) -> None:
    for track in run.track_info:
        try:
            run.client.stop(track)
        except Exception:
            pass
    if run.token is not None:
        run.token.undeclare()
    for name in run.camera_names:
        dep.group.stop(name, grace_s=3.0)
    run.sampler.close()
    run.recorder.close()
    run.client.close()


def run_config(dep: Deployment, cfg: LoadConfig, criteria: Criteria, tag: str, stop: StopFlag,
               start_timeout_s: float = 120.0) -> dict:
    """Run one configuration on the deployment and return its report (see the package docstring)."""
    from rbpose.client import TrackerClient

    run = _Run(Recorder().attach(dep.hub), ProcessSampler().start(), TrackerClient(session=dep.hub))
    t_begin = time.monotonic()
    try:
        _wait_for_deployment(dep, run.client, stop, start_timeout_s)
        _start_cameras(dep, cfg, tag, run)
        watched = [*dep.services, *run.camera_names]
        _start_tracks(dep, cfg, tag, run, start_timeout_s)
        _wait_first_poses(dep, run, stop, watched, start_timeout_s)
        t_first = time.monotonic()
        _sleep(cfg.warmup_s, dep.group, stop, watched)
        t0 = time.time_ns()
        _sleep(cfg.duration_s, dep.group, stop, watched)
        t1 = time.time_ns()
        time.sleep(0.5)  # poses of the window's last frames
        recorded = run.recorder.snapshot()
    finally:
        _close(dep, run)
    return _report(cfg, criteria, run, recorded, (t0, t1), round(t_first - t_begin, 1))


def _report(cfg: LoadConfig, criteria: Criteria, run: _Run, recorded, window: tuple[int, int],
            startup_s: float) -> dict:
    poses, frames, statuses = recorded
    t0, t1 = window
    track_info = run.track_info
    rows, cams = summarise_tracks(poses, frames, track_info, window)
    held, reasons = verdict(rows, criteria)
    procs = summarise_processes(run.sampler.samples, window)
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
        "startup_s": startup_s,
        "held": held,
        "why_not": reasons,
        "bad_messages": run.recorder.bad,
        "summary": _summary(rows, poses, procs, run, window),
        "per_track": rows,
        "per_camera": cams,
        "workers": summarise_workers(statuses, window),
        "processes": procs,
        "stability": summarise_stability(poses, statuses, run.sampler.samples, list(track_info), window,
                                         cfg.stability_period_s, run.sampler.machine),
    }


def _summary(rows: list[dict], poses, procs: list[dict], run: _Run, window: tuple[int, int]) -> dict:
    t0, t1 = window
    seconds = (t1 - t0) / 1e9
    service_cpu = sum(p["cpu_percent_mean"] for p in procs if p["process"] in run.services
                      and not p["process"].startswith("camera:"))
    total_poses = sum(r["poses"] for r in rows)
    rates = [r["measured_rate_hz"] for r in rows]
    p99s = [r["latency_ms"]["p99"] for r in rows if r["latency_ms"]["p99"] is not None]
    machine = [c for t, c, _ in run.sampler.machine if t0 <= t <= t1]
    return {
        "measured_rate_hz_min": min(rates) if rates else 0.0,
        "measured_rate_hz_mean": round(float(np.mean(rates)), 2) if rates else 0.0,
        "ok_rate_hz_min": min((r["ok_rate_hz"] for r in rows), default=0.0),
        "latency_ms_p99_max": max(p99s) if p99s else None,
        "latency_ms_all": percentiles([p.latency_ms for p in poses if t0 <= p.publish_ns <= t1
                                       and p.track in run.track_info]),
        "poses_per_s": round(total_poses / seconds, 2),
        "frames_skipped_fraction": round(
            sum(r["frames_skipped"] for r in rows) / max(1, sum(r["frames_published"] for r in rows)), 3
        ),
        "service_cpu_percent": round(service_cpu, 1),
        "service_cpu_ms_per_pose": round(service_cpu * 10.0 / max(1e-9, total_poses / seconds), 2)
        if total_poses
        else None,
        "machine_cpu_percent_mean": round(float(np.mean(machine)), 1) if machine else None,
    }


class Stopped(Exception):
    pass


def _check(group: ProcessGroup, stop: StopFlag, names: Sequence[str]) -> None:
    """Raise if stopped (Ctrl-C) or if one of the children ``names`` exited with an error."""
    if stop.is_set():
        raise Stopped()
    failed = [n for n in group.failed() if n in names]
    if failed:
        raise LoadError(f"process(es) {', '.join(failed)} exited with an error (see their output above)")


def _sleep(seconds: float, group: ProcessGroup, stop: StopFlag, names: Sequence[str]) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        _check(group, stop, names)
        time.sleep(min(0.1, max(0.0, end - time.monotonic())))
