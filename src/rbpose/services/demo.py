"""``rbpose demo``: the main job. One command runs the whole pipeline on the embedded default bus.

Processes (each its own, started and stopped together; Ctrl-C stops all): a synthetic camera (a shipped YCB
object over a real background, moving, with a full-occlusion period), a GPU worker (the CPU here), a filter
worker and a consumer (``rbpose watch --record``). The track is started from the first frame's pose; no
ground truth is used after that. At the end the run is scored and ``--out DIR`` (default
``runs/<timestamp>/``) holds ``summary.json``, an overlay video, trajectory and error plots, per-frame errors
and the raw recording.

The demo's bus is a peer listening on a loopback endpoint (a free port, or ``--listen tcp/HOST:PORT``); it
prints how to join it from another terminal (``rbpose watch --connect tcp/127.0.0.1:PORT``, or ``rbpose view``).
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import BusConfig
from rbpose.common.paths import model_folder, runs_dir
from rbpose.scene.depth_sensor import DEPTH_NOISE_MODELS

from .camera import depth_arguments
from .filter_worker import budget_arguments, lockstep_arguments
from .gpu_worker import lockstep_arguments as gpu_lockstep_arguments
from .launcher import CpuHog, ProcessGroup, bus_env, free_port

log = logging.getLogger("rbpose.demo")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--object", default="006_mustard_bottle", help="shipped object to track")
    parser.add_argument("--frames", type=int, default=300, help="frames in the synthetic sequence (default 300)")
    parser.add_argument("--fps", type=float, default=30.0, help="camera frame rate (default 30)")
    parser.add_argument("--particles", type=int, default=100, help="particles per track (default 100)")
    parser.add_argument("--occlusion-start", type=float, default=4.0, help="full occlusion start (s; <0: none)")
    parser.add_argument("--occlusion-duration", type=float, default=1.0, help="full occlusion length (s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="output folder (default runs/<timestamp>)")
    parser.add_argument("--no-video", dest="video", action="store_false", help="skip the overlay video")
    parser.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="filter parameter override (repeatable), e.g. likelihood_sigma=0.02",
    )
    parser.add_argument("--budget", metavar="FRACTION|off",
                        help="the filter's adaptive compute budget (as rbpose filter-worker --budget; default: the "
                             "filter's, off with --lockstep)")
    parser.add_argument(
        "--gpu-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra argument for the GPU worker (repeatable), e.g. --gpu-arg=--threads=1",
    )
    parser.add_argument(
        "--listen",
        metavar="tcp/HOST:PORT",
        help="the endpoint of the demo's bus, to join it from other terminals (default: a free port on 127.0.0.1)",
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="publish each frame only once its pose is out (accuracy independent of speed)",
    )
    parser.add_argument("--depth", action="store_true",
                        help="the camera sends the scene's depth too: RGB-D tracking (docs/algorithm.md §18)")
    parser.add_argument("--depth-noise", choices=DEPTH_NOISE_MODELS, default="none",
                        help="with --depth: add a stereo depth camera's errors (rbpose camera --depth-noise)")
    parser.add_argument("--cpu-hog", type=float, default=0.0, metavar="SHARE",
                        help="benchmark under load: a process keeps SHARE (0-1) of one core busy while the demo runs "
                             "(0.6 on a 2-core machine = 30 %% of the CPU; recorded in summary.json)")


def _scene_args(args: argparse.Namespace) -> list[str]:
    out = ["--objects", args.object, "--frames", str(args.frames), "--fps", str(args.fps), "--seed", str(args.seed)]
    if args.occlusion_start >= 0 and args.occlusion_duration > 0:
        out += [
            "--occlusion-start",
            str(int(round(args.occlusion_start * args.fps))),
            "--occlusion-frames",
            str(int(round(args.occlusion_duration * args.fps))),
        ]
    return out


def _scene(args: argparse.Namespace):
    """The synthetic scene the camera process plays, built from the very arguments it is given (so the first
    pose sent to the filter and the overlay video match the published frames)."""
    from rbpose.scene.synth import SyntheticScene

    from . import camera

    parser = argparse.ArgumentParser()
    camera.add_arguments(parser)
    cam = parser.parse_args(["--source", "synthetic", *_scene_args(args)])
    return SyntheticScene(cam.objects.split(","), cam.frames, seed=cam.seed,
                          config=camera.synthetic_config_from_args(cam))


def listen_endpoint(value: str | None) -> tuple[str, str]:
    """``(listen, join)`` endpoints of the demo's bus from ``--listen`` (``tcp/HOST:PORT``; default a free port on
    127.0.0.1): the hub listens on ``listen``; ``join`` is what a process on this host connects to (127.0.0.1
    for a wildcard host). Raises ValueError for a malformed endpoint or a port that is taken."""
    if value is None:
        ep = f"tcp/127.0.0.1:{free_port()}"
        return ep, ep
    proto, _, hostport = value.partition("/")
    host, _, port_s = hostport.rpartition(":")
    if proto != "tcp" or not host or not port_s.isdigit() or not 1 <= int(port_s) <= 65535:
        raise ValueError(f"--listen must be tcp/HOST:PORT with a port in 1..65535, got {value!r}")
    port = int(port_s)
    bind_host = host.strip("[]")
    family = socket.AF_INET6 if ":" in bind_host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((bind_host, port))
        except OSError as exc:
            raise ValueError(f"--listen {value}: cannot listen there ({exc.strerror or exc})") from None
    wildcard = bind_host in ("0.0.0.0", "::")
    join = f"tcp/{'127.0.0.1' if wildcard else host}:{port}"
    return value, join


def run(args: argparse.Namespace) -> int:
    endpoint, join = listen_endpoint(args.listen)
    hog = CpuHog(args.cpu_hog)  # checked before anything starts
    folder = model_folder(args.object)
    out = Path(args.out) if args.out else runs_dir() / datetime.now().strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    scene = _scene(args)
    T0 = scene.poses(0)[0]
    env = bus_env(join)
    stop = StopFlag()
    t_start = time.monotonic()
    print(
        f"rbpose demo: {args.object}, {args.frames} frames at {args.fps:g} Hz, {args.particles} particles -> {out}",
        flush=True,
    )
    print(f"rbpose demo: bus on {endpoint}; join it with: rbpose watch --connect {join}   (or rbpose view "
          f"--connect {join} --foxglove)", flush=True)
    hub_cfg = BusConfig(mode="peer", listen=(endpoint,), connect=(), multicast=False)
    with session(hub_cfg) as hub, ProcessGroup(env, out / "logs", echo=True) as group, hog:
        _start_processes(group, args, folder, out)
        if not _track(hub, group, args, scene, T0, stop, out):
            return 1
    # After Ctrl-C the children were stopped on purpose: their exit codes say nothing.
    failed = [] if stop.is_set() else group.failed()
    if stop.is_set():
        print("rbpose demo: interrupted; all processes stopped", file=sys.stderr)
    report = write_report(out, args, scene, folder)
    scene.close()
    report["wall_s"] = round(time.monotonic() - t_start, 1)
    (out / "summary.json").write_text(json.dumps(report, indent=2))
    print(
        json.dumps(
            {
                k: report[k]
                for k in ("frames", "pose_rate_hz", "latency_ms", "add_auc", "adds_auc", "reacquired_after_s", "device")
            },
            indent=2,
        )
    )
    print(f"rbpose demo: wrote {out}", flush=True)
    if failed:
        print(f"rbpose demo: processes failed: {failed}", file=sys.stderr)
        return 1
    return 0 if not stop.is_set() else 130


def _start_processes(group: ProcessGroup, args: argparse.Namespace, folder: Path, out: Path) -> None:
    """The demo's services, each its own process: GPU worker, filter worker, a recording consumer, the camera."""
    group.start("gpu", ["gpu-worker", "--id", "gpu0", "--model", str(folder),
                        *gpu_lockstep_arguments(0.0 if args.lockstep else args.fps), *args.gpu_arg])
    params = [a for p in args.param for a in ("--param", p)]
    group.start(
        "filter",
        ["filter-worker", "--id", "filter0", "--particles", str(args.particles), "--seed", str(args.seed), *params,
         *budget_arguments(args.budget, 0.0 if args.lockstep else args.fps),
         *lockstep_arguments(0.0 if args.lockstep else args.fps)],
    )
    group.start("consumer", ["watch", "--record", str(out / "recording")])
    group.start("camera", ["camera", "--source", "synthetic", "--camera", "cam0", *_scene_args(args),
                           "--wait-roles", "gpu,filter,consumer", *(["--lockstep", "5"] if args.lockstep else []),
                           *depth_arguments(args)])


def _track(hub, group: ProcessGroup, args: argparse.Namespace, scene, T0, stop: StopFlag, out: Path) -> bool:
    """Start the demo track once the services are up and follow the camera to its end; False if a service
    failed to start."""
    from rbpose.client import TrackerClient

    with TrackerClient(session=hub) as client:
        end = time.monotonic() + 180
        while not (client.workers() and client.filters()) and time.monotonic() < end and not stop.is_set():
            if group.failed() and not stop.is_set():  # after Ctrl-C the children stop on purpose
                print(f"rbpose demo: {', '.join(group.failed())} failed to start (see {out / 'logs'})",
                      file=sys.stderr)
                return False
            time.sleep(0.1)
        if stop.is_set():  # Ctrl-C while the services were still starting
            return True
        client.wait_ready(timeout=1.0)
        client.start("demo", args.object, "cam0", pose=T0, image_size=(scene.config.width, scene.config.height))
        deadline = time.monotonic() + args.timeout
        while group.alive("camera") and not stop.is_set() and time.monotonic() < deadline:
            if group.failed():
                break
            time.sleep(0.2)
        time.sleep(1.0)  # let the last poses arrive
        client.stop("demo")
        time.sleep(0.3)
    return True


def write_report(out: Path, args: argparse.Namespace, scene, folder: Path) -> dict:
    """Score the recording, write plots, the overlay video and per-frame errors; return the summary."""
    from rbpose.evaluation.plots import plot_errors, plot_trajectory
    from rbpose.evaluation.results import write_frame_errors_csv
    from rbpose.evaluation.tracking import ObjectModel, Recording, reacquisition_s, score, summary, timing
    from rbpose.scene.objects import get_object, load_mesh

    rec = Recording.load(out / "recording")
    info = get_object(args.object)
    mesh = load_mesh(info, max_texture_px=64)
    pts = np.asarray(mesh.vertices)
    pts = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), 2000), replace=False)]
    model = ObjectModel(pts, info.diameter_m, info.symmetry == "continuous")
    # Real-time view: a frame the pipeline skipped is scored with the pose a consumer held then (<= 0.5 s old).
    scored = score(rec, {args.object: model}, {"demo": (args.object, "cam0")}, hold_last_s=0.5)
    metrics = summary(scored)
    tm = timing(rec)
    worker = _worker_info(out / "logs" / "gpu.log")
    model_json = json.loads((folder / "model.json").read_text())
    occ = None
    if args.occlusion_start >= 0 and args.occlusion_duration > 0:
        occ = (args.occlusion_start, args.occlusion_start + args.occlusion_duration)
    allm = metrics.get("all", {})
    report = {
        "object": args.object,
        "frames": tm["frames"],
        "frames_scored": len(scored),
        "frames_with_own_pose": sum(s.status not in ("held", "missing") for s in scored),
        "scoring": "frames without their own pose are scored with the last pose published before (<= 0.5 s)",
        "frame_rate_hz": tm["frame_rate_hz"],
        "poses": tm["poses"],
        "pose_rate_hz": tm["pose_rate_hz"],
        "latency_ms": tm["latency_ms"],
        "poses_by_status": tm["poses_by_status"],
        "add_auc": allm.get("add_auc"),
        "adds_auc": allm.get("adds_auc"),
        "add_01d": allm.get("add_01d"),
        "adds_01d": allm.get("adds_01d"),
        "rotation_error_deg_median": allm.get("rotation_error_deg_median"),
        "translation_error_m_median": allm.get("translation_error_m_median"),
        "occlusion_s": occ,
        "reacquired_after_s": reacquisition_s(scored, occ, 0.1 * info.diameter_m) if occ else None,
        "particles": args.particles,
        "budget": args.budget or ("off" if args.lockstep else "default"),
        "depth": args.depth_noise if args.depth else False,
        "cpu_hog": args.cpu_hog,  # share of one core kept busy by another process during the run
        # what the compute budget chose per frame (docs/algorithm.md §16): counts and the round trip aimed at
        "particles_scored": tm["particles"],
        "device": worker.get("device", "unknown"),
        "profile": model_json.get("profile"),
        "model": str(folder),
        "metrics": metrics,
    }
    if scored:
        write_frame_errors_csv(out / "frame_errors.csv", [s.record for s in scored])
        times = np.array([s.time_s for s in scored])
        plot_trajectory(
            out / "trajectory.png",
            times,
            np.array([s.est_t for s in scored]),
            np.array([s.gt_t for s in scored]),
            np.array([s.est_R for s in scored]),
            np.array([s.gt_R for s in scored]),
            title=f"{args.object}: estimate vs ground truth",
        )
        plot_errors(
            out / "errors.png",
            [s.frame_id for s in scored],
            [s.record.translation_error_m for s in scored],
            [s.record.rotation_error_deg for s in scored],
            status=[s.status for s in scored],
            title=f"{args.object}: errors",
        )
        if args.video:
            report["video"] = str(_overlay_video(out, scene, scored, mesh, args))
    return report


def _overlay_video(out: Path, scene, scored, mesh, args) -> Path:
    from tqdm import tqdm

    from rbpose.evaluation.overlay import OverlayVideoWriter, draw_pose_overlay, format_label

    by_frame = {s.frame_id: s for s in scored}
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    cfg = scene.config
    with OverlayVideoWriter(out / "overlay.mp4", args.fps, (cfg.width, cfg.height)) as video:
        for i in tqdm(range(len(scene)), desc="overlay video", unit="frame"):
            img = scene.frame(i).rgb
            s = by_frame.get(i)
            if s is not None and s.status != "missing" and np.isfinite(s.est_t).all():
                colour = (0, 255, 0) if s.status == "ok" else (255, 160, 0)
                img = draw_pose_overlay(
                    img,
                    verts,
                    s.est_R,
                    s.est_t,
                    scene.K,
                    faces=faces,
                    label=format_label(args.object, s.status, s.record.confidence),
                    colour=colour,
                )
            video.write(img)
    return video.path


def _worker_info(path: Path) -> dict:
    """Device and dtype from the GPU worker's start line."""
    try:
        for line in path.read_text().splitlines():
            if line.startswith("rbpose gpu-worker") and " on " in line:
                return {"device": line.rsplit(" on ", 1)[1].strip()}
    except OSError:
        pass
    return {}
