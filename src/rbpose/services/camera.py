"""``rbpose camera``: publish frames from a synthetic scene, a video file, an image folder, a BOP scene or an
OpenCV device, at a set rate (or as fast as possible), through :class:`rbpose.client.CameraClient`.

The synthetic source also publishes the ground truth of every frame on ``cam/<camera>/gt``. Synthetic
frames are rendered before publishing starts (``--no-prerender`` renders live), so the rendering cost does not
disturb the timing of the pipeline it feeds.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import add_bus_arguments, bus_config_from_args
from rbpose.common.geometry import matrix_to_quaternion
from rbpose.proto import ObjectPose

log = logging.getLogger("rbpose.camera")


@dataclass
class CameraFrame:
    """One frame from a source: rgb (H, W, 3) uint8, K (3, 3), optional depth (H, W) float32 m, ground truth
    as ``[(object name, T_cam_obj (4, 4), visible fraction)]`` (empty for real cameras)."""

    rgb: np.ndarray
    K: np.ndarray
    depth: np.ndarray | None = None
    gt: list[tuple[str, np.ndarray, float]] = field(default_factory=list)


def synthetic_config_from_args(args: argparse.Namespace):
    from rbpose.scene.synth import SynthConfig

    return SynthConfig(
        width=args.width,
        height=args.height,
        fps=args.fps if args.fps > 0 else 30.0,
        occlusion_start=args.occlusion_start,
        occlusion_frames=args.occlusion_frames,
        translation_speed=args.translation_speed,
        rotation_speed_deg=args.rotation_speed,
        jpeg_quality=None,
    )


def synthetic_frames(args: argparse.Namespace, prerender: bool) -> Iterator[CameraFrame]:
    """Frames of a deterministic synthetic scene (rendered up front when ``prerender``)."""
    from tqdm import tqdm

    from rbpose.scene.synth import SyntheticScene

    scene = SyntheticScene(
        args.objects.split(","), args.frames, seed=args.seed, config=synthetic_config_from_args(args)
    )

    def make(i: int) -> CameraFrame:
        f = scene.frame(i)
        return CameraFrame(
            f.rgb, f.K, f.depth if args.depth else None, [(o.name, o.T_cam_obj, o.visib_fract) for o in f.objects]
        )

    try:
        if prerender:
            frames = [make(i) for i in tqdm(range(len(scene)), desc="rendering synthetic frames", unit="frame")]
            scene.close()
            while True:
                yield from frames
                if not args.loop:
                    return
        else:
            while True:
                for i in range(len(scene)):
                    yield make(i)
                if not args.loop:
                    return
    finally:
        scene.close()


def _K_from_flag(value: str | None) -> np.ndarray | None:
    if not value:
        return None  # the source guesses one (f = 600 px at 640 px width)
    try:
        fx, fy, cx, cy = (float(v) for v in value.split(","))
    except ValueError:
        raise ValueError(f"--K must be fx,fy,cx,cy, got {value!r}") from None
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def recorded_frames(args: argparse.Namespace) -> Iterator[CameraFrame]:
    """Frames of a video file, an image folder, a BOP scene or an OpenCV device (:mod:`rbpose.scene.sources`)."""
    from rbpose.scene.sources import open_source

    kind = {"video": "video", "images": "images", "bop": "bop", "device": "device"}[args.source]
    spec = f"{kind}:{args.path}" + (f":{args.scene}" if kind == "bop" and args.scene is not None else "")
    while True:
        with open_source(spec, K=_K_from_flag(args.K)) as src:
            for f in src:
                yield CameraFrame(f.rgb, f.K, f.depth if args.depth else None, [(n, T, 1.0) for n, T in f.gt])
        if not args.loop or kind == "device":
            return


SOURCES = ("synthetic", "video", "images", "bop", "device")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--source", choices=SOURCES, default="synthetic")
    parser.add_argument("--camera", default="cam0", help="camera id (default cam0)")
    parser.add_argument("--path", help="video file, image folder, BOP dataset folder, or device index")
    parser.add_argument("--fps", type=float, default=30.0, help="publish rate (0 = as fast as possible)")
    parser.add_argument("--K", help="intrinsics fx,fy,cx,cy for video / image / device sources")
    parser.add_argument("--jpeg", type=int, metavar="QUALITY", help="send JPEG instead of raw RGB")
    parser.add_argument("--depth", action="store_true", help="send depth when the source has it")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument("--lockstep", type=float, metavar="TIMEOUT_S",
                        help="publish the next frame only once every track on this camera published a pose for "
                             "this one (or after TIMEOUT_S): accuracy runs independent of speed")
    parser.add_argument("--wait-roles", help="comma-separated service roles (gpu,filter,...) to wait for first")
    parser.add_argument(
        "--wait-subscribers",
        type=float,
        default=10.0,
        help="wait up to this many seconds for a GPU worker before publishing",
    )
    g = parser.add_argument_group("synthetic source")
    g.add_argument("--objects", default="006_mustard_bottle", help="comma-separated object names")
    g.add_argument("--frames", type=int, default=300, help="scene length in frames")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--width", type=int, default=640)
    g.add_argument("--height", type=int, default=480)
    g.add_argument("--occlusion-start", type=int, help="first frame of a full occlusion")
    g.add_argument("--occlusion-frames", type=int, default=0, help="length of the full occlusion")
    g.add_argument("--translation-speed", type=float, default=0.10, help="m/s")
    g.add_argument("--rotation-speed", type=float, default=30.0, help="deg/s")
    g.add_argument("--no-prerender", dest="prerender", action="store_false", help="render while publishing")
    g = parser.add_argument_group("BOP source")
    g.add_argument("--scene", type=int, help="BOP scene id (default: the first)")


def frames_for(args: argparse.Namespace) -> Iterator[CameraFrame]:
    if args.source == "synthetic":
        return synthetic_frames(args, args.prerender)
    if args.path is None:
        raise ValueError(f"--source {args.source} needs --path")
    return recorded_frames(args)


class _Lockstep:
    """Waits until every track seen on ``camera`` has published a pose for a given frame id."""

    def __init__(self, s, camera: str) -> None:
        import threading

        from rbpose.proto import PoseEstimate, ProtocolError, keys

        self._cond = threading.Condition()
        self._last: dict[str, int] = {}

        def on_pose(sample) -> None:
            try:
                p = PoseEstimate.decode(sample.payload.to_bytes())
            except ProtocolError:
                return
            if p.camera == camera:
                with self._cond:
                    self._last[p.track] = max(p.frame_id, self._last.get(p.track, -1))
                    self._cond.notify_all()

        self._sub = s.declare_subscriber(keys.ALL_POSES, on_pose)

    def wait(self, frame_id: int, timeout: float, stop: StopFlag) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while not stop.is_set():
                if self._last and all(v >= frame_id for v in self._last.values()):
                    return True
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return False


def run(args: argparse.Namespace) -> int:
    from rbpose.client import CameraClient

    stop = StopFlag()
    frames = frames_for(args)
    first = next(frames)  # renders / opens the source before connecting
    period = 1.0 / args.fps if args.fps > 0 else 0.0
    bus = bus_config_from_args(args, role="camera")
    with session(bus) as s, CameraClient(args.camera, session=s, jpeg_quality=args.jpeg) as cam:
        if args.wait_roles:
            from rbpose.common.bus import LivelinessWatcher

            for role in args.wait_roles.split(","):
                w = LivelinessWatcher(s, role.strip())
                while not w.alive() and not stop.is_set():
                    stop.wait(0.05)
                w.close()
            stop.wait(0.5)  # let track commands sent on their arrival reach the filters
        if args.wait_subscribers > 0 and not cam.wait_for_subscribers(args.wait_subscribers):
            log.warning("no GPU worker subscribes to camera %s yet; publishing anyway", args.camera)
        print(f"rbpose camera {args.camera}: publishing ({args.source})", flush=True)
        t_next = time.monotonic()
        n = 0
        frame = first
        lock = _Lockstep(s, args.camera) if args.lockstep else None
        while not stop.is_set():
            stamp = time.time_ns()
            fid = cam.publish(frame.rgb, frame.K, stamp_ns=stamp, depth=frame.depth)
            if frame.gt:
                cam.publish_ground_truth(
                    fid,
                    stamp,
                    [
                        ObjectPose(name, matrix_to_quaternion(T[:3, :3]), T[:3, 3].copy(), float(np.clip(v, 0, 1)))
                        for name, T, v in frame.gt
                    ],
                )
            n += 1
            if lock is not None:
                lock.wait(fid, args.lockstep, stop)
            if args.max_frames and n >= args.max_frames:
                break
            frame = next(frames, None)
            if frame is None:
                break
            if period:
                t_next += period
                delay = t_next - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    t_next = time.monotonic()  # running late: do not try to catch up with a burst
        print(f"rbpose camera {args.camera}: published {n} frames", flush=True)
    return 0
