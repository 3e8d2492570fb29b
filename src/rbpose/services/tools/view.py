"""``rbpose view``: a consumer that draws the poses of a camera's tracks on its frames and writes an overlay
video (MP4) or a window-less PNG stream (``--png-dir``); optionally it also logs to a rerun viewer. With
``--foxglove`` it serves a live Foxglove view instead (images, calibration, transforms, meshes, stats of every
camera and track: :mod:`rbpose.services.tools.foxglove_bridge`).

It subscribes to the camera's full frames (``cam/<camera>/frame``) and to the poses (``track/*/pose``, or one
``--track``) of that camera, and matches them **by frame id**: the last ``--keep-frames`` frames wait in a
buffer until every track that recently published has a pose for them, or until ``--max-lag-ms`` has passed
(or the buffer is full); then they are drawn and written, oldest first. A pose that arrives before its frame
waits for it; a pose whose frame was already written (or dropped) is counted as late.

:class:`FramePoseMatcher` is that bookkeeping, pure (no bus, no I/O); :func:`draw_poses` draws one frame; the
service loop around them only receives, decodes, matches and writes.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
import sys
import threading
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rbpose.common.bus import BadInputLog, FifoSubscriber, StopFlag, session
from rbpose.common.config import add_bus_arguments, bus_config_from_args
from rbpose.proto import Frame, PoseEstimate, ProtocolError, keys

log = logging.getLogger("rbpose.view")

#: contour colour (RGB) per track status
STATUS_COLOURS: dict[str, tuple[int, int, int]] = {
    "ok": (0, 255, 0),
    "initialising": (255, 200, 0),
    "stale": (255, 120, 0),
    "lost": (255, 0, 0),
}
LABEL_STEP_PX = 22  # vertical spacing of the per-track labels (top-left corner)


class ViewInputError(ValueError):
    """Bad arguments or frames given to the viewer (the message names the problem)."""


# --------------------------------------------------------------------------------------------- matching


@dataclass
class MatchedFrame:
    """A frame ready to draw: ``rgb`` (H, W, 3) uint8, ``K`` (3, 3) px, its poses by track id."""

    frame_id: int
    stamp_ns: int
    rgb: np.ndarray
    K: np.ndarray
    poses: dict[str, PoseEstimate] = field(default_factory=dict)


class FramePoseMatcher:
    """Matches one camera's frames and poses by frame id (pure bookkeeping; times in seconds, any clock).

    A buffered frame is released when (a) every *active* track (one that published a pose within
    ``max_lag_s``) has a pose for it and at least one track is active, or (b) it has waited ``max_lag_s``, or
    (c) more than ``keep_frames`` frames are buffered. Frames are released in frame-id order, so a release
    of a newer frame releases the older ones first. A frame id lower than the last released one means the
    camera restarted: the state is reset.
    """

    def __init__(self, keep_frames: int = 8, max_lag_s: float = 1.0, max_pending_poses: int = 1024) -> None:
        if keep_frames < 1:
            raise ViewInputError(f"keep_frames must be >= 1, got {keep_frames}")
        if not (np.isfinite(max_lag_s) and max_lag_s > 0):
            raise ViewInputError(f"max_lag_s must be finite and > 0, got {max_lag_s}")
        self.keep_frames = int(keep_frames)
        self.max_lag_s = float(max_lag_s)
        self.max_pending_poses = int(max_pending_poses)
        self._frames: OrderedDict[int, tuple[MatchedFrame, float]] = OrderedDict()  # frame id -> (frame, arrival)
        self._early: dict[int, dict[str, PoseEstimate]] = {}  # poses whose frame has not arrived yet
        self._track_seen: dict[str, float] = {}  # track -> arrival time of its last pose
        self.last_released = -1
        self.late_poses = 0
        self.resets = 0

    @property
    def buffered(self) -> int:
        """Frames waiting in the buffer."""
        return len(self._frames)

    def add_frame(self, frame: MatchedFrame, now: float) -> list[MatchedFrame]:
        """Buffer a frame (poses that came early are attached); returns the frames released by it."""
        fid = int(frame.frame_id)
        if fid <= self.last_released:
            self._reset()
        frame.poses.update(self._early.pop(fid, {}))
        self._frames[fid] = (frame, now)
        self._frames = OrderedDict(sorted(self._frames.items()))
        return self.poll(now)

    def add_pose(self, pose: PoseEstimate, now: float) -> list[MatchedFrame]:
        """Attach a pose to its frame (or keep it until the frame arrives); returns the frames released."""
        fid = int(pose.frame_id)
        self._track_seen[pose.track] = now
        if fid in self._frames:
            self._frames[fid][0].poses[pose.track] = pose
        elif fid <= self.last_released:
            self.late_poses += 1
        else:
            self._early.setdefault(fid, {})[pose.track] = pose
            if len(self._early) > self.max_pending_poses:  # frames that never came: forget the oldest
                self._early.pop(min(self._early))
        return self.poll(now)

    def active_tracks(self, now: float) -> set[str]:
        """Tracks that published a pose within ``max_lag_s`` of ``now``."""
        return {t for t, seen in self._track_seen.items() if now - seen <= self.max_lag_s}

    def poll(self, now: float) -> list[MatchedFrame]:
        """Frames released at time ``now`` (complete, waited too long, or pushed out), oldest first."""
        active = self.active_tracks(now)
        ready_upto = None  # newest frame id that may be released
        for i, (fid, (frame, arrival)) in enumerate(self._frames.items()):
            complete = bool(active) and active <= frame.poses.keys()
            pushed_out = len(self._frames) - i > self.keep_frames
            if complete or pushed_out or now - arrival >= self.max_lag_s:
                ready_upto = fid
        if ready_upto is None:
            return []
        out = []
        while self._frames and next(iter(self._frames)) <= ready_upto:
            fid, (frame, _) = self._frames.popitem(last=False)
            out.append(frame)
            self.last_released = fid
        for fid in [f for f in self._early if f <= self.last_released]:
            self.late_poses += len(self._early.pop(fid))
        return out

    def flush(self) -> list[MatchedFrame]:
        """Release every buffered frame (at shutdown), oldest first."""
        out = [frame for frame, _ in self._frames.values()]
        if out:
            self.last_released = out[-1].frame_id
        self._frames.clear()
        return out

    def _reset(self) -> None:
        log.info("frame ids went back (camera restarted?): starting over")
        self._frames.clear()
        self._early.clear()
        self.last_released = -1
        self.resets += 1


# --------------------------------------------------------------------------------------------- drawing


class MeshCache:
    """Object meshes for drawing: ``(vertices (V, 3) m, faces (F, 3))`` per object name, loaded once with a
    small texture (``max_texture_px``). An object without a usable mesh (unknown, or its files missing) is
    drawn with axes only, with one warning."""

    def __init__(self, max_texture_px: int = 32, assets_root: str | os.PathLike | None = None) -> None:
        self.max_texture_px = int(max_texture_px)
        self.assets_root = assets_root
        self._meshes: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}

    def get(self, object_name: str) -> tuple[np.ndarray, np.ndarray] | None:
        if object_name not in self._meshes:
            from rbpose.scene.objects import get_object, load_mesh

            try:
                info = get_object(object_name, self.assets_root)
                mesh = load_mesh(info, max_texture_px=self.max_texture_px)
                self._meshes[object_name] = (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces))
            except (KeyError, FileNotFoundError, ValueError) as exc:
                warnings.warn(f"object {object_name!r}: no mesh to draw ({exc}); drawing its axes only",
                              RuntimeWarning, stacklevel=2)
                self._meshes[object_name] = None
        return self._meshes[object_name]


def draw_poses(rgb: np.ndarray, K: np.ndarray, poses: list[PoseEstimate], meshes: MeshCache) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3) uint8 RGB with each pose drawn: the model's outline in its status colour
    (:data:`STATUS_COLOURS`), the object axes, and one label per track ("track: object | status | conf")
    stacked in the top-left corner. ``K`` (3, 3) px; poses in metres, camera frame (OpenCV axes)."""
    from rbpose.common.geometry import quaternion_to_matrix
    from rbpose.evaluation.overlay import draw_axes, draw_label, draw_pose_overlay, format_label

    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ViewInputError(f"frame must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    out = img.copy()
    for i, p in enumerate(sorted(poses, key=lambda p: p.track)):
        R = quaternion_to_matrix(p.quaternion_wxyz)
        t = np.asarray(p.translation_m, np.float64)
        colour = STATUS_COLOURS.get(p.status, (255, 255, 255))
        mesh = meshes.get(p.object)
        if mesh is not None and p.status != "lost":
            axis = 0.25 * float(np.ptp(mesh[0], axis=0).max())
            out = draw_pose_overlay(out, mesh[0], R, t, K, faces=mesh[1], axis_length_m=axis, colour=colour)
        elif p.status != "lost":
            draw_axes(out, R, t, K, length_m=0.05)
        draw_label(out, f"{p.track}: {format_label(p.object, p.status, p.confidence)}",
                   origin=(8, 8 + LABEL_STEP_PX * i), colour=colour)
    return out


# --------------------------------------------------------------------------------------------- outputs


class PngStream:
    """Writes frames as ``<dir>/<camera>_<frame id, 8 digits>.png`` (no window, no video codec needed)."""

    def __init__(self, folder: str | os.PathLike, camera: str) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.camera = camera
        self.frames_written = 0

    def write(self, frame_id: int, rgb: np.ndarray) -> Path:
        import cv2

        path = self.folder / f"{self.camera}_{int(frame_id):08d}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write {path}")
        self.frames_written += 1
        return path

    def close(self) -> None:
        pass


class RerunLog:
    """Logs the overlay images and poses to a rerun viewer (only when the ``rerun`` package is importable)."""

    def __init__(self, camera: str, save: str | None = None) -> None:
        import rerun as rr

        self.rr = rr
        self.camera = camera
        rr.init("rbpose_view", spawn=save is None)
        if save:
            rr.save(save)

    def log(self, frame: MatchedFrame, overlay: np.ndarray) -> None:
        rr = self.rr
        if hasattr(rr, "set_time"):
            rr.set_time("frame", sequence=int(frame.frame_id))
        else:  # older SDKs
            rr.set_time_sequence("frame", int(frame.frame_id))
        rr.log(f"{self.camera}/overlay", rr.Image(overlay))
        for track, p in frame.poses.items():
            q = np.asarray(p.quaternion_wxyz, np.float64)
            rr.log(f"{self.camera}/tracks/{track}", rr.Transform3D(
                translation=np.asarray(p.translation_m, np.float64), rotation=rr.Quaternion(xyzw=[*q[1:], q[0]])))


def rerun_available() -> bool:
    """Whether the optional rerun SDK can be imported."""
    return importlib.util.find_spec("rerun") is not None


# --------------------------------------------------------------------------------------------- service


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--camera", help="camera id (default cam0; with --foxglove: every camera)")
    parser.add_argument("--track", help="only this track (default: every track of the camera)")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--out", help="overlay video file (default overlay.mp4; Motion-JPEG .avi if mp4v fails)")
    out.add_argument("--png-dir", help="write one PNG per frame into this folder instead of a video")
    out.add_argument("--foxglove", action="store_true",
                     help="serve a live Foxglove WebSocket view (images, calibration, /tf, meshes, stats) instead")
    g = parser.add_argument_group("Foxglove (--foxglove)")
    g.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 = any free port)")
    g.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; 0.0.0.0 for other hosts)")
    g.add_argument("--jpeg-quality", type=int, default=80, help="JPEG quality of rgb8 frames sent (1..100)")
    g.add_argument("--max-faces", type=int, default=2000, help="triangles per object mesh sent (decimated)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate written into the video")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--frames", type=int, help="stop after writing this many frames")
    parser.add_argument("--keep-frames", type=int, default=8, help="frames held while waiting for poses")
    parser.add_argument("--max-lag-ms", type=float, default=1000.0, help="longest wait of a frame for its poses")
    parser.add_argument("--max-texture-px", type=int, default=32, help="texture size of the loaded meshes")
    parser.add_argument("--rerun", action="store_true", help="also log to a rerun viewer (needs rerun-sdk)")
    parser.add_argument("--rerun-save", metavar="FILE.rrd", help="with --rerun: save to a file, no viewer")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def _check_args(args: argparse.Namespace) -> None:
    args.camera = args.camera or "cam0"
    keys.check_id(args.camera, "camera")
    if args.track:
        keys.check_id(args.track, "track")
    if args.frames is not None and args.frames < 1:
        raise ViewInputError(f"--frames must be >= 1, got {args.frames}")
    if args.duration is not None and not args.duration > 0:
        raise ViewInputError(f"--duration must be > 0, got {args.duration}")
    if not (np.isfinite(args.fps) and args.fps > 0):
        raise ViewInputError(f"--fps must be > 0, got {args.fps}")
    if (args.rerun or args.rerun_save) and not rerun_available():
        raise ViewInputError("--rerun needs the rerun SDK (pip install rerun-sdk), which is not installed")


class _Overlay:
    """Where matched frames go: the overlay drawn, written to the PNG stream or the video (opened on the first
    frame, one size), logged to rerun; with the counts the command reports."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.meshes = MeshCache(args.max_texture_px)
        self.rerun = RerunLog(args.camera, args.rerun_save) if (args.rerun or args.rerun_save) else None
        self.sink = PngStream(args.png_dir, args.camera) if args.png_dir else None
        self.video_path = Path(args.out or "overlay.mp4")
        self.size: tuple[int, int] | None = None
        self.stats = {"frames_received": 0, "frames_written": 0, "frames_with_poses": 0, "poses_received": 0,
                      "poses_drawn": 0, "frames_skipped_size": 0}

    def done(self) -> bool:
        return self.args.frames is not None and self.stats["frames_written"] >= self.args.frames

    def write(self, frames: list[MatchedFrame]) -> None:
        from rbpose.evaluation.overlay import OverlayVideoWriter

        for f in frames:
            if self.done():
                return
            h, w = f.rgb.shape[:2]
            if self.size is None:
                self.size = (w, h)
                if self.sink is None:
                    self.sink = OverlayVideoWriter(self.video_path, self.args.fps, self.size)
            elif (w, h) != self.size:
                self.stats["frames_skipped_size"] += 1  # a video keeps one size; skip frames of another
                continue
            overlay = draw_poses(f.rgb, f.K, list(f.poses.values()), self.meshes)
            if isinstance(self.sink, PngStream):
                self.sink.write(f.frame_id, overlay)
            else:
                self.sink.write(overlay)
            if self.rerun is not None:
                self.rerun.log(f, overlay)
            self.stats["frames_written"] += 1
            self.stats["frames_with_poses"] += bool(f.poses)
            self.stats["poses_drawn"] += len(f.poses)

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close()

    @property
    def output(self) -> str:
        return str(self.args.png_dir if self.args.png_dir else getattr(self.sink, "path", self.video_path))


def _take(poses: FifoSubscriber, frames: FifoSubscriber, matcher: FramePoseMatcher, out: _Overlay,
          bad: BadInputLog, camera: str) -> None:
    """Decode what arrived (poses of ``camera``, its frames), match them and write what is complete."""
    while (item := poses.get(timeout=0)) is not None:
        p = bad.decode(PoseEstimate, item[1])
        if p is not None and p.camera == camera:
            out.stats["poses_received"] += 1
            out.write(matcher.add_pose(p, time.monotonic()))
    while (item := frames.get(timeout=0)) is not None:
        try:
            fr = Frame.decode(item[1])
            rgb = fr.rgb()
        except ProtocolError as exc:
            bad.refuse(Frame.KIND, str(exc))
            continue
        out.stats["frames_received"] += 1
        out.write(matcher.add_frame(MatchedFrame(fr.frame_id, fr.stamp_ns, rgb, fr.K), time.monotonic()))
    out.write(matcher.poll(time.monotonic()))


def run(args: argparse.Namespace) -> int:
    if getattr(args, "foxglove", False):
        from .foxglove_bridge import run as run_foxglove

        return run_foxglove(args)
    _check_args(args)
    stop = StopFlag()
    bad = BadInputLog(log)
    matcher = FramePoseMatcher(args.keep_frames, args.max_lag_ms / 1e3)
    out = _Overlay(args)
    start = time.monotonic()
    end = start + args.duration if args.duration else None
    try:
        with session(bus_config_from_args(args, role="monitor")) as s:
            wake = threading.Event()
            frames = FifoSubscriber(s, keys.frame(args.camera), maxsize=2 * args.keep_frames + 2, wake=wake)
            poses = FifoSubscriber(s, keys.pose(args.track) if args.track else keys.ALL_POSES, maxsize=10_000,
                                   wake=wake)
            token = s.liveliness().declare_token(keys.alive("consumer", f"view-{os.getpid()}"))
            if not args.quiet:
                print(f"rbpose view: camera {args.camera}, writing to {args.png_dir or out.video_path}",
                      file=sys.stderr, flush=True)
            next_progress = time.monotonic() + 2.0
            while not stop.is_set() and not out.done() and (end is None or time.monotonic() < end):
                wake.wait(0.05)
                wake.clear()
                _take(poses, frames, matcher, out, bad, args.camera)
                if not args.quiet and time.monotonic() >= next_progress:
                    next_progress += 2.0
                    print(f"rbpose view: {out.stats['frames_written']} frames written, {out.stats['poses_drawn']} "
                          f"poses drawn, {matcher.buffered} buffered", file=sys.stderr, flush=True)
            token.undeclare()
            out.stats["frames_dropped_by_subscriber"] = frames.dropped
        out.write(matcher.flush())
    finally:
        out.close()
    stats = dict(out.stats, late_poses=matcher.late_poses, camera_restarts=matcher.resets, bad_messages=bad.total,
                 seconds=round(time.monotonic() - start, 2), output=out.output)
    print(json.dumps(stats), flush=True)
    return 0
