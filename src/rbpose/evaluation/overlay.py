"""Pose overlays on RGB frames and an overlay video writer (OpenCV).

Frames are ``(H, W, 3)`` uint8 **RGB** (as everywhere in rbpose); colours are therefore given as RGB tuples,
and :class:`OverlayVideoWriter` converts to OpenCV's BGR only when writing. Poses follow
:mod:`rbpose.common.geometry`: ``R`` (3, 3), ``t`` (3,) metres, ``x_cam = R @ x_obj + t``, ``K`` (3, 3).

- :func:`silhouette_mask` rasterises the projected mesh triangles (``cv2.fillConvexPoly``) into a mask;
  :func:`draw_contour` draws that mask's outer outline (``cv2.findContours``), or the convex hull of the
  projected vertices when no faces are given.
- :func:`draw_axes` the object axes (x red, y green, z blue) of a given length in metres.
- :func:`draw_label` a small text box; :func:`format_label` "object | status | confidence".
- :func:`draw_pose_overlay` all three at once, returning a new frame.
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from rbpose.common.geometry import project_points

__all__ = [
    "OverlayInputError",
    "silhouette_mask",
    "draw_contour",
    "draw_axes",
    "draw_label",
    "format_label",
    "draw_pose_overlay",
    "OverlayVideoWriter",
]

_SHIFT = 4  # fixed-point fractional bits for cv2 drawing: sub-pixel vertex positions
_SCALE = 1 << _SHIFT
_MIN_Z_M = 1e-3  # points closer than 1 mm to (or behind) the camera are not projected
_AXIS_COLOURS_RGB = ((255, 0, 0), (0, 255, 0), (0, 0, 255))


class OverlayInputError(ValueError):
    """An overlay got a frame, mesh or pose of the wrong shape or type."""


def _check_frame(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", None)
        raise OverlayInputError(f"frame must be (H, W, 3) uint8 RGB, got shape {shape}, dtype {dtype}")
    return image


def _camera_points(vertices: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if v.ndim != 2 or v.shape[1] != 3:
        raise OverlayInputError(f"vertices must have shape (V, 3), got {v.shape}")
    if R.shape != (3, 3) or t.shape != (3,):
        raise OverlayInputError(f"pose must be R (3, 3) and t (3,), got {R.shape} and {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise OverlayInputError("pose contains NaN or inf")
    return v @ R.T + t


def _pixels_fixed(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates as int32 fixed-point for cv2 drawing with ``shift=_SHIFT``; clamped so that far
    off-screen points cannot overflow."""
    return np.round(np.clip(uv, -1e5, 1e5) * _SCALE).astype(np.int32)


def silhouette_mask(
    vertices: np.ndarray,
    faces: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
) -> np.ndarray:
    """Silhouette of a mesh posed at ``(R, t)``: (H, W) uint8 mask, 255 inside, with ``size = (W, H)``.

    ``vertices`` (V, 3) metres, object frame; ``faces`` (F, 3) vertex indices. Each projected triangle is
    filled separately (sub-pixel fixed-point coordinates), so the mask is their union; triangles with a
    vertex behind or within 1 mm of the camera are skipped.
    """
    width, height = int(size[0]), int(size[1])
    mask = np.zeros((height, width), np.uint8)
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise OverlayInputError(f"faces must be an integer array of shape (F, 3), got {f.shape} {f.dtype}")
    pc = _camera_points(vertices, R, t)
    if len(f) and (f.min() < 0 or f.max() >= len(pc)):
        raise OverlayInputError(f"faces index vertices outside [0, {len(pc)})")
    visible = np.all(pc[f, 2] > _MIN_Z_M, axis=1)
    f = f[visible]
    if len(f) == 0:
        return mask
    uv = project_points(np.where(pc[:, 2:3] > _MIN_Z_M, pc, np.array([0.0, 0.0, 1.0])), K)
    triangles = _pixels_fixed(uv)[f].reshape(-1, 3, 1, 2)  # (F, 3, 1, 2)
    # One call per triangle: cv2.fillPoly given several polygons fills them with the even-odd rule, so
    # overlapping triangles (front and back of the mesh) would cancel out. ~1 µs per triangle.
    for tri in triangles:
        cv2.fillConvexPoly(mask, tri, 255, lineType=cv2.LINE_8, shift=_SHIFT)
    return mask


def draw_contour(
    image: np.ndarray,
    vertices: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    faces: np.ndarray | None = None,
    colour: tuple[int, int, int] = (0, 255, 255),
    thickness: int = 2,
) -> np.ndarray:
    """Draw, in place on ``image`` (H, W, 3) uint8 RGB, the outline of the model posed at ``(R, t)``.

    With ``faces`` (F, 3): the outer contours of :func:`silhouette_mask`. Without: the convex hull of the
    projected ``vertices`` (V, 3) metres in front of the camera. Returns ``image``.
    """
    img = _check_frame(image)
    h, w = img.shape[:2]
    if faces is not None:
        mask = silhouette_mask(vertices, faces, R, t, K, (w, h))
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, colour, thickness, lineType=cv2.LINE_AA)
        return img
    pc = _camera_points(vertices, R, t)
    pc = pc[pc[:, 2] > _MIN_Z_M]
    if len(pc) < 3:
        return img
    hull = cv2.convexHull(_pixels_fixed(project_points(pc, K)).reshape(-1, 1, 2))
    cv2.polylines(img, [hull], True, colour, thickness, lineType=cv2.LINE_AA, shift=_SHIFT)
    return img


def draw_axes(
    image: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    length_m: float = 0.05,
    thickness: int = 2,
) -> np.ndarray:
    """Draw, in place, the object frame's axes from its origin: x red, y green, z blue, each ``length_m``
    metres long. Axes whose end is behind the camera are skipped. Returns ``image`` (H, W, 3) uint8 RGB."""
    img = _check_frame(image)
    if not (np.isfinite(length_m) and length_m > 0):
        raise OverlayInputError(f"length_m must be finite and > 0, got {length_m}")
    ends = np.vstack([np.zeros(3), np.eye(3) * length_m])
    pc = _camera_points(ends, R, t)
    if pc[0, 2] <= _MIN_Z_M:
        return img
    uv = _pixels_fixed(project_points(np.where(pc[:, 2:3] > _MIN_Z_M, pc, pc[:1]), K))
    for k in (2, 1, 0):  # z first, so that x and y stay visible when they overlap it
        if pc[k + 1, 2] > _MIN_Z_M:
            cv2.line(img, tuple(uv[0]), tuple(uv[k + 1]), _AXIS_COLOURS_RGB[k], thickness,
                     lineType=cv2.LINE_AA, shift=_SHIFT)
    return img


def format_label(object_name: str, status: str | None = None, confidence: float | None = None) -> str:
    """``"object | status | 0.87"`` (parts left out when None)."""
    parts = [object_name]
    if status:
        parts.append(status)
    if confidence is not None and np.isfinite(confidence):
        parts.append(f"{confidence:.2f}")
    return " | ".join(parts)


def draw_label(
    image: np.ndarray,
    text: str,
    origin: tuple[int, int] = (8, 8),
    colour: tuple[int, int, int] = (255, 255, 255),
    background: tuple[int, int, int] = (0, 0, 0),
    scale: float = 0.5,
) -> np.ndarray:
    """Draw, in place, ``text`` in a filled box whose top-left corner is ``origin`` (u, v) pixels.
    Returns ``image`` (H, W, 3) uint8 RGB."""
    img = _check_frame(image)
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), baseline = cv2.getTextSize(text, font, scale, 1)
    x, y = int(origin[0]), int(origin[1])
    pad = 3
    cv2.rectangle(img, (x, y), (x + tw + 2 * pad, y + th + baseline + 2 * pad), background, -1)
    cv2.putText(img, text, (x + pad, y + pad + th), font, scale, colour, 1, cv2.LINE_AA)
    return img


def draw_pose_overlay(
    image: np.ndarray,
    vertices: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    faces: np.ndarray | None = None,
    label: str | None = None,
    axis_length_m: float = 0.05,
    colour: tuple[int, int, int] = (0, 255, 255),
) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) uint8 RGB with the model outline, the object axes and ``label``
    (e.g. from :func:`format_label`) drawn for the pose ``(R, t)``."""
    out = _check_frame(image).copy()
    draw_contour(out, vertices, R, t, K, faces=faces, colour=colour)
    draw_axes(out, R, t, K, length_m=axis_length_m)
    if label:
        draw_label(out, label)
    return out


# --------------------------------------------------------------------------------------------- video

_CODEC_WORKS: dict[str, bool] = {}


def _codec_round_trips(fourcc: str, suffix: str) -> bool:
    """Whether OpenCV here writes a ``fourcc`` file that it can read back (checked once per process)."""
    if fourcc not in _CODEC_WORKS:
        ok = False
        with tempfile.TemporaryDirectory() as tmp:
            probe = str(Path(tmp) / f"probe{suffix}")
            writer = cv2.VideoWriter(probe, cv2.VideoWriter_fourcc(*fourcc), 10.0, (32, 32))
            if writer.isOpened():
                for i in range(2):
                    writer.write(np.full((32, 32, 3), 100 * i, np.uint8))
                writer.release()
                cap = cv2.VideoCapture(probe)
                ok = bool(cap.isOpened() and cap.read()[0])
                cap.release()
        _CODEC_WORKS[fourcc] = ok
    return _CODEC_WORKS[fourcc]


class OverlayVideoWriter:
    """Writes RGB frames to an MP4 (``mp4v``) file; if this OpenCV cannot write a readable ``mp4v`` file, it
    falls back, with a warning, to Motion-JPEG in an ``.avi`` beside it (see :attr:`path`).

    ``size = (width, height)`` pixels; every frame must be (height, width, 3) uint8 RGB. Use as a context
    manager or call :meth:`close`.
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int]) -> None:
        if not (np.isfinite(fps) and fps > 0):
            raise OverlayInputError(f"fps must be finite and > 0, got {fps}")
        width, height = int(size[0]), int(size[1])
        if width <= 0 or height <= 0:
            raise OverlayInputError(f"size must be positive (width, height), got {size}")
        self.size = (width, height)
        self.fps = float(fps)
        requested = Path(path)
        requested.parent.mkdir(parents=True, exist_ok=True)
        if _codec_round_trips("mp4v", ".mp4"):
            self.path, self.fourcc = requested, "mp4v"
        else:
            self.path, self.fourcc = requested.with_suffix(".avi"), "MJPG"
            warnings.warn(
                f"OpenCV cannot write readable mp4v video here; writing Motion-JPEG to {self.path} instead",
                RuntimeWarning,
                stacklevel=2,
            )
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*self.fourcc), self.fps,
                                       self.size)
        if not self._writer.isOpened():
            raise OSError(f"cv2.VideoWriter could not open {self.path} ({self.fourcc})")
        self.frames_written = 0

    def write(self, frame_rgb: np.ndarray) -> None:
        """Append one (height, width, 3) uint8 RGB frame."""
        frame = _check_frame(frame_rgb)
        if (frame.shape[1], frame.shape[0]) != self.size:
            raise OverlayInputError(
                f"frame is {frame.shape[1]}x{frame.shape[0]} but the video is {self.size[0]}x{self.size[1]}"
            )
        if self._writer is None:
            raise OverlayInputError(f"video {self.path} is already closed")
        self._writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        self.frames_written += 1

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> OverlayVideoWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
