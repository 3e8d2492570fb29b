"""Publish frames from your own code: :class:`CameraClient`.

A camera is anything that produces RGB images with known intrinsics: a USB camera read with OpenCV, a ROS
image topic, a video file (``examples/publish_video.py``). Each :meth:`CameraClient.publish` sends the frame
(pixels, for the GPU workers) and a small notice without pixels (for the filter workers, which only need the
stamp and the intrinsics).
"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from rbpose.common.bus import data_publisher, frame_publisher, open_session
from rbpose.common.config import BusConfig, bus_config_from
from rbpose.proto import Frame, GroundTruth, ObjectPose, keys
from rbpose.proto.camera import Intrinsics
from rbpose.proto.messages import MAX_IMAGE_SIDE

__all__ = ["CameraClient", "check_intrinsics"]


def check_intrinsics(K: np.ndarray | Intrinsics) -> np.ndarray:
    """``K`` as a (3, 3) float64 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.

    Raises ValueError naming the problem (wrong shape, NaN, fx or fy <= 0, skew, last row not ``0 0 1``): it is
    :meth:`rbpose.proto.camera.Intrinsics.from_K`, the rule of the wire decoder, so a frame that leaves
    :meth:`CameraClient.publish` is never refused later.
    """
    return Intrinsics.from_K(K).K


class CameraClient:
    """A camera on the bus: ``publish(rgb, K)`` sends one frame (and its small notice for the filters).

    ``rgb``: (H, W, 3) uint8 RGB; ``K``: (3, 3) intrinsics in pixels; ``stamp_ns``: capture time in integer
    nanoseconds (defaults to now, ``time.time_ns()``); ``depth``: optional (H, W) float32 metres (0 = no
    reading; NaN / inf are sent as 0). Frames are latest-wins (dropped under congestion, never queued).
    ``jpeg_quality`` (1..100) compresses frames (use it across hosts; None sends raw RGB).
    ``has_subscribers`` tells whether any GPU worker currently listens to this camera. Use as a context
    manager, or call :meth:`close`.

    ``config`` are the connection settings (default: :func:`rbpose.common.config.bus_config_from`, i.e. file,
    environment, then peer on loopback); ``session`` shares an already open Zenoh session instead (it is then
    not closed by :meth:`close`).
    """

    def __init__(
        self,
        camera: str,
        config: BusConfig | None = None,
        *,
        session: zenoh.Session | None = None,
        jpeg_quality: int | None = None,
    ) -> None:
        self.camera = keys.check_id(camera, "camera")
        if jpeg_quality is not None and not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100 or None, got {jpeg_quality}")
        self._own = session is None
        self.session = session if session is not None else open_session(config or bus_config_from())
        self.jpeg_quality = jpeg_quality
        self._frames = frame_publisher(self.session, keys.frame(camera))
        self._info = data_publisher(self.session, keys.frame_info(camera))
        self._gt = data_publisher(self.session, keys.ground_truth(camera), reliable_block=True)
        self._token = self.session.liveliness().declare_token(keys.alive("camera", camera))
        self._closed = False
        self.next_frame_id = 0
        self.published = 0

    @property
    def has_subscribers(self) -> bool:
        """True when at least one subscriber (a GPU worker) matches this camera's frames."""
        return bool(self._frames.matching_status.matching)

    def wait_for_subscribers(self, timeout: float = 10.0) -> bool:
        """Block until a GPU worker subscribes to this camera (or ``timeout`` s); returns whether one did."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.has_subscribers:
                return True
            time.sleep(0.05)
        return self.has_subscribers

    def publish(
        self,
        rgb: np.ndarray,
        K: np.ndarray,
        *,
        stamp_ns: int | None = None,
        depth: np.ndarray | None = None,
        frame_id: int | None = None,
    ) -> int:
        """Publish one frame; returns its frame id (``next_frame_id``, counting up from 0, unless given).

        Raises ValueError for a bad image (not (H, W, 3) uint8, larger than 4096 px), bad intrinsics (see
        :func:`check_intrinsics`), a depth image of another size or with negative values, or a negative
        stamp or frame id; RuntimeError once closed.
        """
        if self._closed:
            raise RuntimeError(f"camera {self.camera!r} is closed")
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
            raise ValueError(f"image {w}x{h} is empty or larger than {MAX_IMAGE_SIDE} px on a side")
        K = check_intrinsics(K)
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float32)
            if depth.shape != (h, w):
                raise ValueError(f"depth must be ({h}, {w}) like the image, got {depth.shape}")
            if not np.isfinite(depth).all():  # NaN / inf is how many sensors say "no reading": send 0
                depth = np.where(np.isfinite(depth), depth, np.float32(0.0))
            if (depth < 0).any():
                raise ValueError(f"depth must be >= 0 metres (0 = no reading), got a minimum of {depth.min()}")
        fid = self.next_frame_id if frame_id is None else int(frame_id)
        stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
        if fid < 0 or stamp < 0:
            raise ValueError(f"frame_id and stamp_ns must be >= 0, got {fid} and {stamp}")
        frame = Frame.from_rgb(self.camera, fid, stamp, K, rgb, jpeg_quality=self.jpeg_quality, depth=depth)
        frame.publish_ns = time.time_ns()
        self._frames.put(frame.encode())
        self._info.put(frame.info().encode())
        self.next_frame_id = fid + 1
        self.published += 1
        return fid

    def publish_ground_truth(self, frame_id: int, stamp_ns: int, objects: list[ObjectPose]) -> None:
        """Publish the true poses of a synthetic frame (for live scoring by consumers)."""
        self._gt.put(GroundTruth(self.camera, frame_id, stamp_ns, list(objects)).encode())

    def close(self) -> None:
        """Withdraw the camera from the bus (idempotent); closes the session if this client opened it."""
        if self._closed:
            return
        self._closed = True
        for entity in (self._token, self._frames, self._info, self._gt):
            try:
                entity.undeclare()
            except Exception:  # already undeclared, or the session is gone
                pass
        if self._own:
            self.session.close()

    def __enter__(self) -> CameraClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
