"""Intel RealSense cameras as a frame source (``pyrealsense2``): colour, and optionally depth aligned to colour.

:class:`RealSenseSource` streams colour (``rgb8``) and, with ``depth=True``, depth (``z16``) from one camera
through an ``rs.pipeline``; each frameset is passed through ``rs.align(rs.stream.color)``, so the depth image
is resampled into the colour camera (same size and intrinsics as the colour image) and converted to float32
metres with the device's depth scale (0 = no reading). ``K`` is the colour stream's intrinsics as the device
reports them (the pinhole part: rbpose models no lens distortion; a colour stream with non-zero distortion
coefficients is logged once). Stamps are the frames' capture times: the device's timestamp in milliseconds
where its domain is the host clock (``global_time``, the default of D400 cameras, or ``system_time``), else the
host clock when the frameset arrived (``hardware_clock`` counts from the camera's boot).

Tests run it without a camera on the SDK's software device (``rs.software_device``): given as ``device``, it
is handed to the pipeline with ``pipeline.set_device`` and everything else — config, streams, align, depth
scale, intrinsics, stamps — takes the same path as for a real camera.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from .sources import FrameSource, SourceFrame

log = logging.getLogger("rbpose.realsense")

__all__ = ["RealSenseError", "RealSenseSource", "import_pyrealsense2"]


class RealSenseError(FileNotFoundError):
    """The RealSense SDK is missing, or no (matching) camera can be opened or delivers frames; the message says
    which. A FileNotFoundError like :class:`rbpose.scene.sources.DeviceSource`'s for a missing OpenCV camera, so
    the ``rbpose`` command reports it as an error line, not a traceback."""


def import_pyrealsense2():
    """The ``pyrealsense2`` module, or :class:`RealSenseError` saying why it cannot be imported (not installed:
    ``pip install pyrealsense2``, which has wheels for CPython 3.x on x86_64 Linux and Windows; or a missing
    system library, typically ``libusb-1.0``)."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        if getattr(exc, "name", None) == "pyrealsense2" or "No module named" in str(exc):
            raise RealSenseError("the RealSense source needs pyrealsense2 (pip install pyrealsense2), which is not "
                                 "installed for this Python/platform") from None
        raise RealSenseError(f"pyrealsense2 is installed but cannot be loaded: {exc} (Debian/Ubuntu: apt-get "
                             "install libusb-1.0-0)") from None
    return rs


class RealSenseSource(FrameSource):
    """One RealSense camera: colour ``width`` × ``height`` px at ``fps`` Hz, plus depth aligned to colour
    (metres) when ``depth``. ``serial`` picks a camera (default: the first one found); ``device`` (an
    ``rs.device``, e.g. a software device) is used instead of looking one up; ``timeout_ms`` bounds the wait
    for each frameset. Raises :class:`RealSenseError` when the SDK is missing or the camera cannot be started
    with these streams; ValueError for bad arguments.
    """

    def __init__(self, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 30,
                 depth: bool = False, device: Any | None = None, timeout_ms: int = 5000,
                 max_frames: int | None = None) -> None:
        for name, v in (("width", width), ("height", height), ("fps", fps), ("timeout_ms", timeout_ms)):
            if not isinstance(v, int | np.integer) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        rs = import_pyrealsense2()
        self.rs = rs
        self.fps = float(fps)
        self.depth_enabled = bool(depth)
        self.timeout_ms = int(timeout_ms)
        self.max_frames = max_frames
        self.pipeline = rs.pipeline()
        config = rs.config()
        if device is not None:
            self.pipeline.set_device(device)
        else:  # look first: the pipeline would wait 15 s for a camera that is not there
            found = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()
                     if d.supports(rs.camera_info.serial_number)]
            if not found or (serial and str(serial) not in found):
                which = f"serial {serial}" if serial else "any camera"
                there = f"connected: {', '.join(found)}" if found else "no RealSense camera connected"
                raise RealSenseError(f"cannot start a RealSense camera ({which}): {there} (check the USB 3 cable "
                                     "and the permissions: librealsense's udev rules)")
            if serial:
                config.enable_device(str(serial))
        config.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
        if self.depth_enabled:
            config.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
        try:
            profile = self.pipeline.start(config)
        except RuntimeError as exc:
            which = f"serial {serial}" if serial else "any camera"
            raise RealSenseError(f"cannot start a RealSense camera ({which}) with colour {width}x{height} @ {fps} Hz"
                                 f"{' and depth' if depth else ''}: {exc}") from None
        dev = profile.get_device()
        self.serial = dev.get_info(rs.camera_info.serial_number) if dev.supports(rs.camera_info.serial_number) else ""
        self.depth_scale = dev.first_depth_sensor().get_depth_scale() if self.depth_enabled else None
        self.align = rs.align(rs.stream.color) if self.depth_enabled else None
        self._running = True
        self._warned_distortion = False
        log.info("RealSense %s: colour %dx%d @ %d Hz%s", self.serial or "?", width, height, fps,
                 f", depth aligned to colour (scale {self.depth_scale:g} m)" if depth else "")

    def intrinsics_K(self, video_profile: Any) -> np.ndarray:
        """The (3, 3) pinhole K (px) of a video stream profile."""
        i = video_profile.as_video_stream_profile().get_intrinsics()
        if not self._warned_distortion and any(abs(c) > 1e-9 for c in i.coeffs):
            log.warning("RealSense colour stream has distortion (%s %s); rbpose uses its pinhole part only",
                        i.model, list(i.coeffs))
            self._warned_distortion = True
        return np.array([[i.fx, 0.0, i.ppx], [0.0, i.fy, i.ppy], [0.0, 0.0, 1.0]])

    def _stamp_ns(self, frame: Any, arrived_ns: int) -> int:
        rs = self.rs
        domain = frame.get_frame_timestamp_domain()
        if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            return int(round(frame.get_timestamp() * 1e6))
        return arrived_ns

    def __iter__(self) -> Iterator[SourceFrame]:
        k = 0
        while self._running and (self.max_frames is None or k < self.max_frames):
            try:
                frames = self.pipeline.wait_for_frames(self.timeout_ms)
            except RuntimeError as exc:
                raise RealSenseError(f"RealSense {self.serial or '?'}: no frames for {self.timeout_ms} ms "
                                     f"({exc})") from None
            arrived = time.time_ns()
            if self.align is not None:
                frames = self.align.process(frames)
            colour = frames.get_color_frame()
            if not colour:
                continue
            rgb = np.array(colour.get_data(), dtype=np.uint8, copy=True)
            depth = None
            if self.align is not None:
                d = frames.get_depth_frame()
                if not d:
                    continue  # colour without its depth (the first frames of a stream): wait for a pair
                depth = np.asarray(d.get_data(), dtype=np.uint16).astype(np.float32) * np.float32(self.depth_scale)
            yield SourceFrame(rgb, depth, self.intrinsics_K(colour.get_profile()), self._stamp_ns(colour, arrived),
                              index=k)
            k += 1

    def close(self) -> None:
        if self._running:
            self._running = False
            try:
                self.pipeline.stop()
            except RuntimeError:
                pass
