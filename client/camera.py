"""Publish frames from your own code: :class:`CameraClient`."""

from __future__ import annotations

import time

import numpy as np
import zenoh

from rbpose.common.bus import data_publisher, frame_publisher, open_session
from rbpose.common.config import BusConfig, bus_config_from
from rbpose.proto import Frame, GroundTruth, ObjectPose, keys


class CameraClient:
    """A camera on the bus: ``publish(rgb, K)`` sends one frame (and its small notice for the filters).

    ``rgb``: (H, W, 3) uint8 RGB; ``K``: (3, 3) intrinsics in pixels; ``stamp_ns``: capture time (defaults to
    now); ``depth``: optional (H, W) float32 metres. Frames are latest-wins (dropped under congestion, never
    queued). ``jpeg_quality`` compresses frames (use it across hosts). ``has_subscribers`` tells whether any
    GPU worker currently listens. Use as a context manager, or call :meth:`close`.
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
        self._own = session is None
        self.session = session if session is not None else open_session(config or bus_config_from())
        self.jpeg_quality = jpeg_quality
        self._frames = frame_publisher(self.session, keys.frame(camera))
        self._info = data_publisher(self.session, keys.frame_info(camera))
        self._gt = data_publisher(self.session, keys.ground_truth(camera), reliable_block=True)
        self._token = self.session.liveliness().declare_token(keys.alive("camera", camera))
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
        """Publish one frame; returns its frame id (monotonic per camera unless given)."""
        fid = self.next_frame_id if frame_id is None else int(frame_id)
        stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float32)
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
        for entity in (self._token, self._frames, self._info, self._gt):
            try:
                entity.undeclare()
            except Exception:
                pass
        if self._own:
            self.session.close()

    def __enter__(self) -> CameraClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
