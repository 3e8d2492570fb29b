"""``rbpose camera``: publish frames from a synthetic scene, a video file, an image folder, a BOP scene, an
OpenCV device, an Intel RealSense camera or an MCAP recording, at a set rate (or as fast as possible), through
:class:`rbpose.client.CameraClient`.

The synthetic source also publishes the ground truth of every frame on ``cam/<camera>/gt``. Synthetic
frames are rendered before publishing starts (``--no-prerender`` renders live), so the rendering cost does not
disturb the timing of the pipeline it feeds.

Timing and stamps by source: ``realsense`` frames go out as the device delivers them, stamped with their
capture time; ``mcap`` frames keep their recorded frame ids and the recorded intervals between their stamps
(all stamps shifted by one constant so that the first frame is stamped "now"), and are paced by those
intervals unless ``--fps`` is given (``--fps 0``: as fast as possible; with ``--lockstep``: as fast as the
tracks follow); every other source is paced at ``--fps`` (default 30) and stamped at publication — except with
``--lockstep``, where a frame's time is the scene's, not the machine's: frames without capture stamps are
stamped on a virtual clock at ``--stamp-fps`` (default: ``--fps`` when > 0, else 30 Hz) from the first
publication, so the filter's motion model (its time step is the stamp difference) and every figure in seconds
are the same on a fast and a slow machine (stamped at publication, a lockstep frame's interval was the
pipeline's processing time: measured, the fast-motion scenes then tracked worse on a faster CPU and differently
in every run).
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import add_bus_arguments, bus_config_from_args
from rbpose.common.geometry import matrix_to_quaternion
from rbpose.proto import ObjectPose
from rbpose.scene.depth_sensor import DEPTH_NOISE_MODELS

log = logging.getLogger("rbpose.camera")


@dataclass
class CameraFrame:
    """One frame from a source: rgb (H, W, 3) uint8, K (3, 3), optional depth (H, W) float32 m, ground truth
    as ``[(object name, T_cam_obj (4, 4), visible fraction)]`` (empty for real cameras), and where the source
    has them the capture stamp (ns) and recorded frame id."""

    rgb: np.ndarray
    K: np.ndarray
    depth: np.ndarray | None = None
    gt: list[tuple[str, np.ndarray, float]] = field(default_factory=list)
    stamp_ns: int | None = None  # capture time (ns) where the source knows it (realsense, mcap)
    frame_id: int | None = None  # the recorded frame id (mcap)


def synthetic_config_from_args(args: argparse.Namespace):
    from rbpose.scene.synth import SynthConfig

    return SynthConfig(
        width=args.width,
        height=args.height,
        fps=args.fps if args.fps else 30.0,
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


def mcap_frames(args: argparse.Namespace) -> Iterator[CameraFrame]:
    """Frames of one camera of an MCAP recording (:class:`rbpose.scene.recording.McapSource`): the recorded
    camera named ``--camera`` if the file has it, else the file's only camera."""
    from rbpose.scene.recording import McapRecording, McapSource

    with McapRecording(args.path) as rec:
        cameras = rec.cameras
    recorded = args.camera if args.camera in cameras else None
    while True:
        with McapSource(args.path, recorded) as src:
            for f in src:
                yield CameraFrame(f.rgb, f.K, f.depth if args.depth else None, [(n, T, 1.0) for n, T in f.gt],
                                  stamp_ns=f.stamp_ns, frame_id=f.frame_id)
        if not args.loop:
            return


def realsense_frames(args: argparse.Namespace) -> Iterator[CameraFrame]:
    """Colour (and with ``--depth``, depth aligned to colour, metres) of a RealSense camera
    (:class:`rbpose.scene.realsense.RealSenseSource`), stamped with their capture time."""
    from rbpose.scene.realsense import RealSenseSource

    with RealSenseSource(serial=args.serial, width=args.width, height=args.height, fps=int(args.fps or 30),
                         depth=args.depth) as src:
        for f in src:
            yield CameraFrame(f.rgb, f.K, f.depth, stamp_ns=f.stamp_ns)


SOURCES = ("synthetic", "video", "images", "bop", "device", "realsense", "mcap")


def depth_arguments(args: argparse.Namespace) -> list[str]:
    """The camera flags that pass a command's ``--depth`` / ``--depth-noise`` on (``eval``, ``bench accuracy``,
    ``demo`` take the same two), or nothing without ``--depth``."""
    return ["--depth", "--depth-noise", args.depth_noise] if args.depth else []


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--source", choices=SOURCES, default="synthetic")
    parser.add_argument("--camera", default="cam0", help="camera id (default cam0)")
    parser.add_argument("--path", help="video file, image folder, BOP dataset folder, device index, or MCAP file")
    parser.add_argument("--fps", type=float,
                        help="publish rate (default 30; 0 = as fast as possible; mcap: default the recorded timing; "
                             "realsense: the stream rate, default 30)")
    parser.add_argument("--K", help="intrinsics fx,fy,cx,cy for video / image / device sources")
    parser.add_argument("--jpeg", type=int, metavar="QUALITY", help="send JPEG instead of raw RGB")
    parser.add_argument("--depth", action="store_true",
                        help="send depth when the source has it (realsense: stream depth aligned to colour)")
    parser.add_argument("--depth-noise", choices=DEPTH_NOISE_MODELS, default="none",
                        help="with --depth: add a stereo depth camera's errors to the source's depth (z² noise, "
                             "1 mm steps, holes at edges and on dark surfaces; rbpose.scene.depth_sensor), seeded "
                             "per frame by --seed (default none: the depth as the source has it)")
    parser.add_argument("--serial", help="realsense: the camera's serial number (default: the first camera found)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument("--lockstep", type=float, metavar="TIMEOUT_S",
                        help="publish the next frame only once every track on this camera published a pose for "
                             "this one (or after TIMEOUT_S): accuracy runs independent of speed")
    parser.add_argument("--stamp-fps", type=float,
                        help="with --lockstep: the rate of the virtual clock that stamps frames without capture "
                             "stamps (the scene's capture rate; default --fps when > 0, else 30)")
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
    g.add_argument("--width", type=int, default=640, help="image width, px (synthetic and realsense)")
    g.add_argument("--height", type=int, default=480, help="image height, px (synthetic and realsense)")
    g.add_argument("--occlusion-start", type=int, help="first frame of a full occlusion")
    g.add_argument("--occlusion-frames", type=int, default=0, help="length of the full occlusion")
    g.add_argument("--translation-speed", type=float, default=0.10, help="m/s")
    g.add_argument("--rotation-speed", type=float, default=30.0, help="deg/s")
    g.add_argument("--no-prerender", dest="prerender", action="store_false", help="render while publishing")
    g = parser.add_argument_group("BOP source")
    g.add_argument("--scene", type=int, help="BOP scene id (default: the first)")


def frames_for(args: argparse.Namespace) -> Iterator[CameraFrame]:
    if args.fps is not None and not (np.isfinite(args.fps) and args.fps >= 0):
        raise ValueError(f"--fps must be >= 0, got {args.fps}")
    if args.source == "synthetic":
        return synthetic_frames(args, args.prerender)
    if args.source == "realsense":
        return realsense_frames(args)
    if args.path is None:
        raise ValueError(f"--source {args.source} needs --path")
    if args.source == "mcap":
        return mcap_frames(args)
    return recorded_frames(args)


class _Pacer:
    """When to publish the next frame: at ``1 / fps`` intervals, by the recorded stamps of the frames
    (``recorded``), or not at all (``period_s`` 0, e.g. a camera that paces itself). Never catches up with a
    burst after running late. ``clock`` (seconds, monotonic) is injectable for tests."""

    def __init__(self, period_s: float, recorded: bool, clock=time.monotonic) -> None:
        self.period_s, self.recorded, self.clock = period_s, recorded, clock
        self._t_next = clock()
        self._last_stamp: int | None = None

    def delay(self, frame: CameraFrame) -> float:
        """Seconds to wait before publishing ``frame`` (called once per frame, after the previous one)."""
        now = self.clock()
        if self.recorded and frame.stamp_ns is not None:
            step = 0.0 if self._last_stamp is None else max(0, frame.stamp_ns - self._last_stamp) / 1e9
            self._last_stamp = frame.stamp_ns
            step = min(step, 5.0)  # a gap in the recording is not replayed as a long silence
        else:
            step = self.period_s
        self._t_next += step
        if self._t_next < now:
            self._t_next = now  # running late: do not try to catch up with a burst
        return self._t_next - now


def _pacer(args: argparse.Namespace) -> _Pacer:
    if args.source == "realsense":
        return _Pacer(0.0, recorded=False)  # the device delivers at its stream rate (--fps)
    if args.fps is not None:
        return _Pacer(1.0 / args.fps if args.fps > 0 else 0.0, recorded=False)
    if args.source == "mcap":
        return _Pacer(0.0, recorded=True)
    return _Pacer(1.0 / 30.0, recorded=False)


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
    stamp_fps = args.stamp_fps if args.stamp_fps is not None else (args.fps if args.fps else 30.0)
    if not (math.isfinite(stamp_fps) and stamp_fps > 0):
        raise ValueError(f"--stamp-fps must be a positive number of frames per second, got {stamp_fps}")
    frames = frames_for(args)
    first = next(frames, None)  # renders / opens the source before connecting
    if first is None:
        raise ValueError(f"--source {args.source}: no frames to publish")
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
        n = 0
        frame = first
        lock = _Lockstep(s, args.camera) if args.lockstep else None
        shift: int | None = None  # mcap: recorded stamp -> published stamp
        virtual_t0: int | None = None  # lockstep: the virtual clock's start
        last_stamp = -1
        pacer = _pacer(args)
        pacer.delay(first)
        sensor = None
        if args.depth_noise == "stereo":
            from rbpose.scene.depth_sensor import StereoDepthModel

            sensor = StereoDepthModel()
        while not stop.is_set():
            if args.source == "mcap" and frame.stamp_ns is not None:
                if shift is None or frame.stamp_ns + shift <= last_stamp:  # first frame, or the file looped
                    shift = max(time.time_ns(), last_stamp + 1) - frame.stamp_ns
                stamp = frame.stamp_ns + shift
            elif frame.stamp_ns is not None:
                stamp = frame.stamp_ns
            elif lock is not None:  # the scene's time (module docstring)
                virtual_t0 = time.time_ns() if virtual_t0 is None else virtual_t0
                stamp = virtual_t0 + round(n * 1e9 / stamp_fps)
            else:
                stamp = time.time_ns()
            last_stamp = stamp
            fid_in = frame.frame_id if frame.frame_id is not None and frame.frame_id >= cam.next_frame_id else None
            depth = frame.depth
            if sensor is not None and depth is not None:
                depth = sensor.apply(depth, frame.rgb, np.random.default_rng((int(args.seed), n)))
            fid = cam.publish(frame.rgb, frame.K, stamp_ns=stamp, depth=depth, frame_id=fid_in)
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
            delay = pacer.delay(frame)
            if delay > 0:
                stop.wait(delay)
        print(f"rbpose camera {args.camera}: published {n} frames", flush=True)
    return 0
