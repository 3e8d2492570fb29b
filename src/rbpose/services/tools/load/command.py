"""The ``rbpose load`` command line: arguments, the deployment (spawned or connected), sweeps, the JSON report."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import BusConfig, add_bus_arguments, bus_config_from_args
from rbpose.common.paths import shipped_model_folders
from rbpose.services.launcher import ProcessGroup, bus_env, free_port

from .config import Criteria, LoadConfig, LoadError, object_cycle, resolve_object_names, sweep_shapes
from .runner import Deployment, Stopped, run_config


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


@dataclass(frozen=True)
class LoadPlan:
    """What ``rbpose load`` was asked for, checked (typed; nothing below the command line sees argparse)."""

    base: LoadConfig
    names: list[str]
    criteria: Criteria
    spawn: bool
    particle_counts: list[int]
    sweep: bool
    sweep_max_tracks: int
    sweep_max_cameras: int
    start_timeout_s: float
    filters: int
    gpu_args: list[str]


def plan_from_args(args: argparse.Namespace) -> LoadPlan:
    """The checked plan of a command line (raises :class:`LoadError` naming the bad option)."""
    names = resolve_object_names(args.object_names, list(shipped_model_folders()))
    if args.filters < 1:
        raise LoadError(f"--filters must be >= 1, got {args.filters}")
    if not (0 <= args.rate_tolerance < 1) or args.target_hz <= 0 or args.max_p99_ms <= 0:
        raise LoadError("--target-hz and --max-p99-ms must be > 0, --rate-tolerance in [0, 1)")
    connecting = bool(args.connect or args.config or args.mode)
    if args.spawn and connecting:
        raise LoadError("--spawn starts its own deployment: drop the connection flags (or --spawn)")
    if args.sweep and args.sweep_max_tracks < 1:
        raise LoadError(f"--sweep-max-tracks must be >= 1, got {args.sweep_max_tracks}")
    base = LoadConfig(
        cameras=args.cameras, objects=object_cycle(args.objects, names), fps=args.fps, duration_s=args.duration,
        warmup_s=args.warmup, particles=args.particles, width=args.width, height=args.height, frames=args.frames,
        translation_speed=args.translation_speed, rotation_speed_deg=args.rotation_speed,
        stability_period_s=args.stability_period,
    )
    return LoadPlan(base, names, Criteria(args.target_hz, args.rate_tolerance, args.max_p99_ms), not connecting,
                    _particle_counts(args.particles_sweep), args.sweep, args.sweep_max_tracks,
                    args.sweep_max_cameras, args.start_timeout, args.filters, list(args.gpu_arg))


def _spawn_services(dep: Deployment, plan: LoadPlan) -> None:
    folders = shipped_model_folders()
    models = [a for n in dict.fromkeys(plan.names) for a in ("--model", str(folders[n]))]
    dep.group.start("gpu", ["gpu-worker", "--id", "gpu0", *models, *plan.gpu_args])
    dep.services.append("gpu")
    for k in range(plan.filters):
        extra = ["--particles", str(plan.base.particles)] if plan.base.particles else []
        dep.group.start(f"filter{k}", ["filter-worker", "--id", f"filter{k}", "--seed", str(k), *extra])
        dep.services.append(f"filter{k}")


def _runs(dep: Deployment, plan: LoadPlan, stop: StopFlag) -> dict:
    """The runs the plan asks for: a sweep (then, optionally, particle counts on its largest held shape),
    particle counts alone, or one configuration."""
    if plan.sweep:
        out = _sweep(dep, plan, stop)
        best = out.get("largest_held")
        if plan.particle_counts and best:
            shape = replace(plan.base, cameras=best["cameras"],
                            objects=object_cycle(best["objects_per_camera"], plan.names))
            out["particles_sweep"] = _particles_sweep(dep, shape, plan, stop)
        return out
    if plan.particle_counts:
        return {"particles_sweep": _particles_sweep(dep, plan.base, plan, stop)}
    return run_config(dep, plan.base, plan.criteria, f"{dep.prefix}-r0", stop, plan.start_timeout_s)


def run(args: argparse.Namespace) -> int:
    plan = plan_from_args(args)
    stop = StopFlag()
    t_start = time.monotonic()
    report: dict = {
        "command": "rbpose load " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["load"] else sys.argv[1:]),
        "deployment": "spawned" if plan.spawn else "connected",
        "machine": _machine(),
        "criteria": plan.criteria.to_json(),
    }
    log_dir = Path(args.log_dir) if args.log_dir else None
    if plan.spawn:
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
            dep = Deployment(hub, cam_flags, group, plan.spawn)
            if plan.spawn:
                _spawn_services(dep, plan)
            else:
                dep.where = f"Zenoh {hub_cfg.mode} connecting to {', '.join(hub_cfg.connect) or 'nothing'}"
            try:
                report.update(_runs(dep, plan, stop))
            except Stopped:
                report["interrupted"] = True
                status = 130
    except LoadError as exc:
        report["error"] = str(exc)
        _emit(report, args.json_out)
        raise
    report["wall_s"] = round(time.monotonic() - t_start, 1)
    _emit(report, args.json_out)
    return status


def _emit(report: dict, json_out: str | None) -> None:
    text = json.dumps(report, indent=2)
    print(text, flush=True)
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(text + "\n")


def _brief(r: dict) -> dict:
    keep = ("config", "cameras", "objects_per_camera", "tracks", "particles", "held", "why_not", "summary")
    out = {k: r[k] for k in keep}
    out["workers"] = [{k: w[k] for k in ("worker", "rois_per_s", "mean_batch_rois", "queue_depth_max",
                                         "requests_counted_per_s")}
                      for w in r["workers"]]
    out["processes"] = {p["process"]: {"cpu": p["cpu_percent_mean"], "rss_mib": p["rss_mib_max"]}
                        for p in r["processes"]}
    out["per_track"] = {t["track"]: {"hz": t["measured_rate_hz"], "ok_hz": t["ok_rate_hz"],
                                     "p50": t["latency_ms"]["p50"], "p99": t["latency_ms"]["p99"],
                                     "skipped": t["frames_skipped"]}
                        for t in r["per_track"]}
    return out


def _sweep(dep: Deployment, plan: LoadPlan, stop: StopFlag) -> dict:
    results, largest = [], None
    for k, (c, o) in enumerate(sweep_shapes(plan.sweep_max_tracks, plan.sweep_max_cameras)):
        cfg = replace(plan.base, cameras=c, objects=object_cycle(o, plan.names))
        print(f"rbpose load: sweep {cfg.label()} ({cfg.tracks} tracks)", file=sys.stderr, flush=True)
        r = run_config(dep, cfg, plan.criteria, f"{dep.prefix}-r{k}", stop, plan.start_timeout_s)
        results.append(_brief(r))
        print(f"rbpose load: {cfg.label()} {'held' if r['held'] else 'failed'}: {json.dumps(r['summary'])}",
              file=sys.stderr, flush=True)
        if not r["held"]:
            break
        largest = {k2: r[k2] for k2 in ("config", "cameras", "objects_per_camera", "tracks", "summary")}
    return {"sweep": results, "largest_held": largest}


def _particles_sweep(dep: Deployment, cfg: LoadConfig, plan: LoadPlan, stop: StopFlag) -> list[dict]:
    out = []
    for k, n in enumerate(plan.particle_counts):
        run_cfg = replace(cfg, particles=n)
        print(f"rbpose load: {run_cfg.label()} with {n} particles", file=sys.stderr, flush=True)
        out.append(_brief(run_config(dep, run_cfg, plan.criteria, f"{dep.prefix}-p{k}", stop,
                                     plan.start_timeout_s)))
    return out
