"""The RealSense source without hardware: the SDK's own software device (``rs.software_device``) with a colour and
a depth sensor, their stream profiles, intrinsics and extrinsics; frames are injected from the test and read back
through the source's real code path (``rs.pipeline`` + ``rs.config`` + ``rs.align``, the device's depth scale)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rbpose.scene.realsense import RealSenseError, RealSenseSource, import_pyrealsense2

try:
    rs = import_pyrealsense2()
except RealSenseError as exc:  # no wheel for this Python/platform, or libusb missing
    pytest.skip(str(exc), allow_module_level=True)

W, H, FPS = 320, 240, 30
COLOUR = (300.0, 302.0, 161.0, 119.0)  # fx, fy, cx, cy (px)
DEPTH = (250.0, 250.0, 158.0, 122.0)  # a different camera: align must resample
BASELINE_M = 0.015  # depth -> colour translation along x (a D435's is about that)
DEPTH_UNITS = 0.001  # metres per z16 unit


def _intrinsics(fx: float, fy: float, cx: float, cy: float):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, fx, fy, cx, cy
    i.model, i.coeffs = rs.distortion.none, [0.0] * 5
    return i


class SoftwareCamera:
    """A software RealSense: colour (rgb8) and depth (z16) sensors; :meth:`inject` sends one frame pair."""

    def __init__(self, serial: str = "SW0001", domain=None) -> None:
        self.domain = rs.timestamp_domain.system_time if domain is None else domain
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.device.register_info(rs.camera_info.name, "rbpose test camera")
        self.depth_sensor = self.device.add_sensor("Depth")
        self.colour_sensor = self.device.add_sensor("Color")
        self.depth_profile = self.depth_sensor.add_video_stream(self._stream(rs.stream.depth, 0, 2, rs.format.z16,
                                                                             DEPTH), True)
        self.colour_profile = self.colour_sensor.add_video_stream(self._stream(rs.stream.color, 1, 3, rs.format.rgb8,
                                                                               COLOUR), True)
        self.depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS)
        ext = rs.extrinsics()
        ext.rotation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
        ext.translation = [BASELINE_M, 0.0, 0.0]
        self.depth_profile.register_extrinsics_to(self.colour_profile, ext)
        self.device.create_matcher(rs.matchers.default)

    @staticmethod
    def _stream(kind, uid: int, bpp: int, fmt, intr):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = kind, 0, uid, W, H, FPS, bpp, fmt
        vs.intrinsics = _intrinsics(*intr)
        return vs

    def inject(self, i: int, rgb: np.ndarray, depth_units: np.ndarray, stamp_ms: float) -> None:
        for sensor, profile, data, bpp in ((self.depth_sensor, self.depth_profile, depth_units, 2),
                                           (self.colour_sensor, self.colour_profile, rgb, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = np.ascontiguousarray(data), bpp, bpp * W
            f.timestamp, f.domain, f.frame_number = stamp_ms, self.domain, i
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = DEPTH_UNITS
            sensor.on_video_frame(f)


def _scene(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i``: a colour image unique to ``i``; depth a plane at 0.8 m with a 20 px square at 0.5 m."""
    rgb = np.random.default_rng(i).integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 800, np.uint16)
    depth[110:130, 150:170] = 500
    return rgb, depth


def _read(cam: SoftwareCamera, n: int, depth: bool) -> tuple[list, list[float]]:
    """Read ``n`` frames through a :class:`RealSenseSource` on ``cam``, injected in lockstep: the next frame pair
    once the source has handed out the previous one (1 s at most: a pair the pipeline drops is not waited for; up
    to 3 n pairs). Returns the frames and the capture stamps (ms) of the pairs offered."""
    t0 = time.time() * 1e3
    stamps = [t0 + 1000.0 * i / FPS + 0.25 for i in range(3 * n)]
    src = RealSenseSource(width=W, height=H, fps=FPS, depth=depth, device=cam.device, timeout_ms=3000, max_frames=n)
    frames: list = []
    errors: list[BaseException] = []
    handed_out = threading.Condition()
    done = threading.Event()

    def read() -> None:
        try:
            for f in src:
                with handed_out:
                    frames.append(f)
                    handed_out.notify_all()
        except BaseException as exc:  # raised again in the test's thread
            errors.append(exc)
        finally:
            with handed_out:
                done.set()
                handed_out.notify_all()

    reader = threading.Thread(target=read, daemon=True)
    try:
        assert src.serial == "SW0001" and (src.depth_scale == pytest.approx(DEPTH_UNITS) if depth else True)
        reader.start()
        for i in range(3 * n):
            if done.is_set():
                break
            rgb, depth_units = _scene(i)
            before = len(frames)
            cam.inject(i, rgb, depth_units, stamps[i])
            with handed_out:
                handed_out.wait_for(lambda before=before: len(frames) > before or done.is_set(), timeout=1.0)
        reader.join(10)
    finally:
        src.close()
    if errors:
        raise errors[0]
    return frames, stamps


def test_colour_and_aligned_depth_in_metres_with_intrinsics_and_capture_stamps():
    frames, stamps = _read(SoftwareCamera(), 5, depth=True)
    assert len(frames) == 5
    fx, fy, cx, cy = COLOUR
    for f in frames:
        assert np.array_equal(f.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        i = [k for k, s in enumerate(stamps) if abs(s * 1e6 - f.stamp_ns) < 1e3]  # the injected capture stamp
        assert len(i) == 1, f.stamp_ns
        rgb, _ = _scene(i[0])
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8 and np.array_equal(f.rgb, rgb)
        d = f.depth
        assert d.shape == (H, W) and d.dtype == np.float32  # resampled into the colour image
        # the far plane: 0.8 m wherever the depth camera sees it (a few pixels at the borders have no reading)
        plane = d[20:60, 20:80]
        assert np.allclose(plane[plane > 0], 0.8, atol=1e-6) and (plane > 0).mean() > 0.95
        # the near square, where the geometry puts it: depth pixel -> 3D -> + baseline -> colour pixel
        dfx, dfy, dcx, dcy = DEPTH
        z = 0.5
        x, y = (159.5 - dcx) / dfx * z + BASELINE_M, (119.5 - dcy) / dfy * z
        u, v = fx * x / z + cx, fy * y / z + cy
        assert d[int(round(v)), int(round(u))] == pytest.approx(0.5, abs=1e-6), (u, v)
        near = np.argwhere(np.isclose(d, 0.5))
        assert np.allclose(near.mean(axis=0), [v, u], atol=1.0)
        assert 0.7 * (20 * 300 / 250) ** 2 < len(near) < 1.3 * (20 * 300 / 250) ** 2  # scaled by fx_c / fx_d
    ids = [k for f in frames for k, s in enumerate(stamps) if abs(s * 1e6 - f.stamp_ns) < 1e3]
    assert ids == sorted(ids)


def test_colour_only_and_hardware_clock_stamps_fall_back_to_the_host_clock():
    before = time.time_ns()
    frames, _ = _read(SoftwareCamera(domain=rs.timestamp_domain.hardware_clock), 3, depth=False)
    after = time.time_ns()
    assert len(frames) == 3 and all(f.depth is None for f in frames)
    assert all(before <= f.stamp_ns <= after for f in frames)  # the camera's own clock is not epoch time
    assert [f.stamp_ns for f in frames] == sorted(f.stamp_ns for f in frames)


def test_bad_arguments_and_a_missing_camera_are_clear_errors():
    with pytest.raises(ValueError, match="width"):
        RealSenseSource(width=0)
    with pytest.raises(RealSenseError, match="NO-SUCH-SERIAL"):
        RealSenseSource(serial="NO-SUCH-SERIAL")
    proc = subprocess.run([sys.executable, "-m", "rbpose.services.cli", "camera", "--source", "realsense",
                           "--serial", "NO-SUCH-SERIAL", "--depth"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "cannot start a RealSense camera (serial NO-SUCH-SERIAL)" in proc.stderr, (
        proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
