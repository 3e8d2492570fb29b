"""Track two objects on one camera and draw their axes on the frames (OpenCV).

    python examples/track_two_objects.py clip.mp4 006_mustard_bottle 003_cracker_box --out two.mp4
    python examples/track_two_objects.py clip.mp4 006_mustard_bottle 003_cracker_box \\
        --box 250,140,120,200 --box 60,200,150,180 --out frames/      # PNGs in frames/

This one script is the camera and the consumer: it publishes the video's frames (``CameraClient``), starts one
track per object (``TrackerClient.start``, from a 2D box ``x,y,w,h`` in pixels of the first frame, or a
detector-free global search without ``--box``), and draws each frame with the estimates of *that* frame
(x red, y green, z blue; the label says object, status and confidence). Poses arrive a little after their
frame, so frames wait in a short buffer until both tracks answered (or ``max_lag`` frames passed). Needs a
GPU worker serving both objects and a filter worker (``rbpose up`` or ``rbpose gpu-worker`` +
``rbpose filter-worker``). Both clients share one Zenoh session.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rbpose.client import CameraClient, PoseEstimate, TrackerClient
from rbpose.common.bus import session
from rbpose.common.config import BusConfig, add_bus_arguments, bus_config_from_args
from rbpose.evaluation.overlay import OverlayVideoWriter, draw_axes, draw_label, format_label

DEFAULT_FPS = 30.0
LABEL_COLOURS = ((255, 255, 0), (0, 255, 255))  # RGB, one per track


def video_intrinsics(width: int, height: int) -> np.ndarray:
    """Pinhole (3, 3) in pixels: f = 600 px at 640 px width, principal point at the image centre."""
    f = 600.0 * width / 640.0
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def draw_estimates(
    rgb: np.ndarray, K: np.ndarray, estimates: list[PoseEstimate | None], axis_length_m: float = 0.08
) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3) uint8 with, for each estimate (None: no pose yet), its axes (unless the
    track is lost) and a label row at the top left."""
    out = rgb.copy()
    for i, est in enumerate(estimates):
        colour = LABEL_COLOURS[i % len(LABEL_COLOURS)]
        if est is None:
            draw_label(out, "waiting for a pose", origin=(8, 8 + 24 * i), colour=colour)
            continue
        if est.status != "lost":
            T = est.matrix()
            draw_axes(out, T[:3, :3], T[:3, 3], K, length_m=axis_length_m)
        draw_label(out, format_label(est.object, est.status, est.confidence), origin=(8, 8 + 24 * i), colour=colour)
    return out


class _FrameSink:
    """Writes drawn frames to an MP4 (``.mp4`` / ``.avi`` path) or numbered PNGs (a folder)."""

    def __init__(self, out: Path, fps: float, size: tuple[int, int]) -> None:
        self.video: OverlayVideoWriter | None = None
        self.folder: Path | None = None
        if out.suffix.lower() in (".mp4", ".avi", ".mkv"):
            self.video = OverlayVideoWriter(out, fps, size)
            self.path = self.video.path
        else:
            out.mkdir(parents=True, exist_ok=True)
            self.folder = self.path = out
        self.written = 0

    def write(self, rgb: np.ndarray) -> None:
        if self.video is not None:
            self.video.write(rgb)
        else:
            cv2.imwrite(str(self.folder / f"{self.written:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self.written += 1

    def close(self) -> None:
        if self.video is not None:
            self.video.close()


def main(
    conf: BusConfig,
    video: str | Path,
    objects: tuple[str, str],
    out: str | Path,
    boxes: list[tuple[float, float, float, float] | None] | None = None,
    camera: str = "cam0",
    fps: float | None = None,
    K: np.ndarray | None = None,
    max_lag: int = 15,
    settle_s: float = 3.0,
    wait_ready_s: float = 30.0,
    stop: threading.Event | None = None,
) -> dict[str, Any]:
    """Track ``objects`` (two object names) on the frames of ``video``, write the drawn frames to ``out``.

    ``boxes``: per object an initial (x, y, w, h) box in pixels of the first frame, or None (global search).
    ``fps``: publishing rate (None: the file's). ``K``: (3, 3) intrinsics in pixels (None: f = 600 px at
    640 px width, centred). ``max_lag``: frames kept waiting for their poses before being drawn with what has
    arrived. ``settle_s``: after the last frame, wait that long for its poses. Raises NotReachableError when no
    GPU worker / filter worker comes up within ``wait_ready_s`` s or a filter does not take a track up.
    Returns ``{"frames", "written", "out", "poses": {track: count}, "statuses": {track: {status: count}}}``.
    """
    if len(objects) != 2:
        raise ValueError(f"give two object names, got {list(objects)}")
    boxes = list(boxes) if boxes is not None else [None, None]
    if len(boxes) != 2:
        raise ValueError(f"give one box (or None) per object, got {len(boxes)}")
    path = Path(video)
    if not path.is_file():
        raise FileNotFoundError(f"video file {path} not found")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"OpenCV cannot open {path} as a video")
    width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    file_fps = float(cap.get(cv2.CAP_PROP_FPS))
    rate = fps or (file_fps if np.isfinite(file_fps) and file_fps > 0 else DEFAULT_FPS)
    K = video_intrinsics(width, height) if K is None else np.asarray(K, np.float64)
    tracks = [f"{camera}.{name}" for name in objects]
    stop = stop or threading.Event()
    sink: _FrameSink | None = None
    per_frame: dict[int, dict[str, PoseEstimate]] = {}  # frame id -> track -> estimate of that frame
    latest: dict[str, PoseEstimate] = {}  # track -> newest estimate
    statuses: dict[str, dict[str, int]] = {t: {} for t in tracks}
    pending: deque[tuple[int, np.ndarray]] = deque()  # frames waiting for their poses
    drawn: dict[str, PoseEstimate] = {}  # track -> estimate shown on the last written frame
    published = 0

    def collect(poses) -> None:
        while (est := poses.get(timeout=0)) is not None:
            if est.track in statuses:
                per_frame.setdefault(est.frame_id, {})[est.track] = est
                if est.track not in latest or est.frame_id >= latest[est.track].frame_id:
                    latest[est.track] = est
                statuses[est.track][est.status] = statuses[est.track].get(est.status, 0) + 1

    def _newest_before(track: str, fid: int) -> PoseEstimate | None:
        est = drawn.get(track)
        return est if est is not None and est.frame_id <= fid else None

    def flush(force: bool = False) -> None:
        answered = min((latest[t].frame_id if t in latest else -1) for t in tracks)
        while pending and (force or pending[0][0] <= answered or len(pending) > max_lag):
            fid, rgb = pending.popleft()
            mine = per_frame.pop(fid, {})
            # A frame whose estimate was skipped by the filter (latest-wins) shows the track's newest older one.
            shown = [mine.get(t) or _newest_before(t, fid) for t in tracks]
            sink.write(draw_estimates(rgb, K, shown))
            for late in [k for k in per_frame if k < fid]:  # estimates of frames already written
                del per_frame[late]
            for t, est in zip(tracks, shown, strict=True):
                if est is not None:
                    drawn[t] = est

    try:
        with session(conf) as s, TrackerClient(session=s) as tracker, CameraClient(camera, session=s) as cam:
            tracker.wait_ready(wait_ready_s)
            sink = _FrameSink(Path(out), rate, (width, height))
            with tracker.poses(camera=camera) as poses:
                for track, name, box in zip(tracks, objects, boxes, strict=True):
                    tracker.start(track, name, camera, bbox=box, image_size=(width, height))
                for track in tracks:
                    tracker.wait_track(track, timeout=10.0)
                cam.wait_for_subscribers(10.0)
                t0, start_ns = time.monotonic(), time.time_ns()
                try:
                    while not stop.is_set():
                        ok, bgr = cap.read()
                        if not ok:
                            break
                        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
                        due = published / rate
                        delay = t0 + due - time.monotonic()
                        if delay > 0 and stop.wait(delay):
                            break
                        fid = cam.publish(rgb, K, stamp_ns=start_ns + round(due * 1e9))
                        pending.append((fid, rgb))
                        published += 1
                        collect(poses)
                        flush()
                    last = published - 1
                    end = time.monotonic() + settle_s
                    while time.monotonic() < end and not all(
                        t in latest and latest[t].frame_id >= last for t in tracks
                    ):
                        time.sleep(0.02)
                        collect(poses)
                    collect(poses)
                    flush(force=True)
                finally:
                    for track in tracks:
                        tracker.stop(track)
    finally:
        cap.release()
        if sink is not None:
            sink.close()
    return {
        "frames": published,
        "written": sink.written,
        "out": str(sink.path),
        "poses": {t: sum(statuses[t].values()) for t in tracks},
        "statuses": statuses,
    }


def _box(text: str) -> tuple[float, float, float, float]:
    try:
        x, y, w, h = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a box is x,y,w,h in pixels, got {text!r}") from None
    return (x, y, w, h)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Track two objects on one camera and draw their axes.")
    add_bus_arguments(parser)
    parser.add_argument("video", help="video file to publish as the camera")
    parser.add_argument("objects", nargs=2, metavar="OBJECT", help="the two object names (models the GPU serves)")
    parser.add_argument("--out", default="two_objects.mp4", help="output .mp4 / .avi, or a folder for PNGs")
    parser.add_argument("--box", type=_box, action="append", metavar="X,Y,W,H",
                        help="initial box of each object in the first frame (give it twice); default: search")
    parser.add_argument("--camera", default="cam0", help="camera id on the bus")
    parser.add_argument("--fps", type=float, help="publishing rate (default: the file's)")
    args = parser.parse_args()
    if args.box is not None and len(args.box) != 2:
        parser.error("give --box twice (one per object), or not at all")
    try:
        summary = main(bus_config_from_args(args), args.video, tuple(args.objects), args.out, boxes=args.box,
                       camera=args.camera, fps=args.fps)
    except KeyboardInterrupt:
        sys.exit(130)
    print(f"{summary['written']} frames drawn to {summary['out']}; poses per track: {summary['poses']}")
