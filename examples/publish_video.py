"""Publish a video file as an rbpose camera (``rbpose.client.CameraClient``).

    python examples/publish_video.py clip.mp4 --camera cam0              # at the file's frame rate
    python examples/publish_video.py clip.mp4 --camera cam0 --fps 10     # at 10 frames per second
    python examples/publish_video.py clip.mp4 --fx 615 --cx 320 --cy 240 --loop

A video file carries no intrinsics: give the focal length and principal point in pixels (``--fx``, ``--fy``,
``--cx``, ``--cy``); by default f = 600 px at 640 px width (a RealSense-like camera) and the principal point at
the image centre. Capture stamps follow the video's own timeline (frame i at ``start + i / fps``), so the
filters see the true frame interval even when publishing is late. Start tracks on the camera with
``rbpose track start`` or ``TrackerClient.start`` (see ``examples/print_poses.py`` to watch the poses).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from rbpose.client import CameraClient
from rbpose.common.config import BusConfig, add_bus_arguments, bus_config_from_args

DEFAULT_FPS = 30.0


def video_intrinsics(
    width: int,
    height: int,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
) -> np.ndarray:
    """A (3, 3) pinhole matrix in pixels for a ``width`` x ``height`` video.

    Defaults: fx = 600 px scaled by ``width / 640``, fy = fx, principal point at the image centre
    ((width - 1) / 2, (height - 1) / 2)."""
    f = 600.0 * width / 640.0 if fx is None else float(fx)
    return np.array(
        [
            [f, 0.0, (width - 1) / 2.0 if cx is None else float(cx)],
            [0.0, f if fy is None else float(fy), (height - 1) / 2.0 if cy is None else float(cy)],
            [0.0, 0.0, 1.0],
        ]
    )


def open_video(path: str | Path) -> tuple[cv2.VideoCapture, int, int, float]:
    """``(capture, width, height, fps)`` of a video file; FileNotFoundError / ValueError when unreadable.
    ``fps`` is the file's frame rate, or 30 when the file does not say."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"video file {p} not found")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise ValueError(f"OpenCV cannot open {p} as a video")
    width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    return cap, width, height, fps if np.isfinite(fps) and fps > 0 else DEFAULT_FPS


def main(
    conf: BusConfig,
    path: str | Path,
    camera: str = "video",
    fps: float | None = None,
    K: np.ndarray | None = None,
    jpeg_quality: int | None = None,
    loop: bool = False,
    max_frames: int | None = None,
    wait_subscribers_s: float = 5.0,
    stop: threading.Event | None = None,
) -> int:
    """Publish the frames of the video at ``path`` as camera ``camera``; returns how many were published.

    ``fps``: publishing rate in frames per second (None: the file's rate; 0: as fast as possible, stamps from
    the wall clock). ``K``: (3, 3) intrinsics in pixels (None: :func:`video_intrinsics`). ``jpeg_quality``:
    compress frames on the wire (1..100). ``loop``: start again at the end of the file. ``max_frames``: stop
    after that many frames. ``wait_subscribers_s``: wait that long for a GPU worker before the first frame
    (a warning, not an error, if none comes). ``stop``: set it to stop from another thread.
    """
    cap, width, height, file_fps = open_video(path)
    rate = file_fps if fps is None else float(fps)
    if rate < 0:
        raise ValueError(f"fps must be >= 0, got {fps}")
    K = video_intrinsics(width, height) if K is None else np.asarray(K, np.float64)
    stop = stop or threading.Event()
    published = 0
    try:
        with CameraClient(camera, conf, jpeg_quality=jpeg_quality) as cam:
            if wait_subscribers_s > 0 and not cam.wait_for_subscribers(wait_subscribers_s):
                print(f"warning: no GPU worker subscribes to camera {camera!r}; publishing anyway", file=sys.stderr)
            t0, start_ns = time.monotonic(), time.time_ns()
            while not stop.is_set() and (max_frames is None or published < max_frames):
                ok, bgr = cap.read()
                if not ok:
                    if not loop or published == 0:
                        break
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                rgb = np.ascontiguousarray(bgr[:, :, ::-1])  # OpenCV decodes BGR; rbpose frames are RGB
                if rate > 0:
                    due = published / rate  # seconds after the first frame, on the video's timeline
                    delay = t0 + due - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                    stamp_ns = start_ns + round(due * 1e9)
                else:
                    stamp_ns = time.time_ns()
                cam.publish(rgb, K, stamp_ns=stamp_ns)
                published += 1
    finally:
        cap.release()
    return published


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Publish a video file as an rbpose camera.")
    add_bus_arguments(parser)
    parser.add_argument("path", help="video file (anything OpenCV reads: MP4, AVI, ...)")
    parser.add_argument("--camera", default="video", help="camera id on the bus (default: video)")
    parser.add_argument("--fps", type=float, help="frames per second (default: the file's; 0: as fast as possible)")
    parser.add_argument("--fx", type=float, help="focal length x, pixels (default 600 at 640 px width)")
    parser.add_argument("--fy", type=float, help="focal length y, pixels (default fx)")
    parser.add_argument("--cx", type=float, help="principal point x, pixels (default: image centre)")
    parser.add_argument("--cy", type=float, help="principal point y, pixels (default: image centre)")
    parser.add_argument("--jpeg", type=int, metavar="QUALITY", help="JPEG-compress frames on the wire (1..100)")
    parser.add_argument("--loop", action="store_true", help="start again at the end of the file")
    parser.add_argument("--max-frames", type=int, help="stop after this many frames")
    parser.add_argument("--wait-subscribers", type=float, default=5.0, help="seconds to wait for a GPU worker")
    args = parser.parse_args()
    _, w, h, _ = open_video(args.path)
    intrinsics = video_intrinsics(w, h, args.fx, args.fy, args.cx, args.cy)
    try:
        n = main(
            bus_config_from_args(args),
            args.path,
            camera=args.camera,
            fps=args.fps,
            K=intrinsics,
            jpeg_quality=args.jpeg,
            loop=args.loop,
            max_frames=args.max_frames,
            wait_subscribers_s=args.wait_subscribers,
        )
    except KeyboardInterrupt:
        sys.exit(130)
    print(f"published {n} frames of {args.path} as camera {args.camera!r}", file=sys.stderr)
