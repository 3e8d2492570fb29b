"""Frame sources: iterables of :class:`SourceFrame` from a synthetic scene, a video file, an image folder,
a BOP scene, an OpenCV camera, an Intel RealSense camera (:mod:`rbpose.scene.realsense`) or an MCAP recording
(:mod:`rbpose.scene.recording`). Pure producers (no bus, no pacing): ``rbpose camera`` publishes them.

:func:`open_source` parses a short spec::

    synth:006_mustard_bottle,005_tomato_soup_can   (options: frames, seed, config)
    video:/path/clip.mp4      images:/path/folder     bop:/path/dataset[:scene_id]     device:0
    realsense:[SERIAL]        mcap:/path/run.mcap     (options: camera)
    /path/clip.mp4 | /path/folder | /path/bop_dataset | /path/run.mcap  (guessed from the path)

Intrinsics: sources without calibration (video, images, device) use ``K`` if given, else a guess
(:func:`rbpose.scene.synth.default_K`: f = 600 px at 640 px width) — pass the real ``K`` for real poses.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rbpose.proto.camera import Intrinsics

__all__ = [
    "SourceFrame",
    "FrameSource",
    "SyntheticSource",
    "VideoSource",
    "ImageFolderSource",
    "BopSource",
    "DeviceSource",
    "open_source",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass
class SourceFrame:
    """rgb (H, W, 3) uint8; depth (H, W) float32 metres or None; K (3, 3); stamp_ns; gt: list of
    (object name, T_cam_obj (4, 4) metres), empty when there is no ground truth."""

    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    stamp_ns: int
    gt: list[tuple[str, np.ndarray]] = field(default_factory=list)
    index: int = 0


class FrameSource:
    """Base class: iterate to get frames; ``fps`` is the nominal rate (None if unknown); close when done."""

    fps: float | None = None

    def __iter__(self) -> Iterator[SourceFrame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        """Release the underlying resource (file, camera, renderer)."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _guess_K(K: np.ndarray | None, width: int, height: int) -> np.ndarray:
    from rbpose.scene.synth import default_K

    if K is None:
        return default_K(width, height)
    return Intrinsics.from_K(K).K  # the one validation of a camera matrix (rbpose.proto.camera)


def _stamp0(start_ns: int | None) -> int:
    return time.time_ns() if start_ns is None else int(start_ns)


class SyntheticSource(FrameSource):
    """Frames of a :class:`~rbpose.scene.synth.SyntheticScene`; ``loop`` restarts at the end (same frames)."""

    def __init__(self, objects: Sequence, n_frames: int = 300, seed: int = 0, config=None,
                 start_ns: int | None = None, loop: bool = False) -> None:
        from rbpose.scene.synth import SyntheticScene

        self.scene = SyntheticScene(objects, n_frames, seed=seed, config=config)
        self.fps = self.scene.config.fps
        self.start_ns, self.loop = start_ns, loop

    def __iter__(self) -> Iterator[SourceFrame]:
        t0 = _stamp0(self.start_ns)
        k = 0
        while True:
            for i in range(self.scene.n_frames):
                f = self.scene.frame(i)
                yield SourceFrame(f.rgb, f.depth, f.K, t0 + int(round(k * 1e9 / self.fps)),
                                  [(o.name, o.T_cam_obj) for o in f.objects], index=k)
                k += 1
            if not self.loop:
                return

    def close(self) -> None:
        self.scene.close()


class VideoSource(FrameSource):
    """Frames of a video file (``cv2.VideoCapture``); stamps from the file's timestamps."""

    def __init__(self, path: str | os.PathLike, K: np.ndarray | None = None, start_ns: int | None = None,
                 loop: bool = False) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"video file {self.path} not found")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise ValueError(f"cannot open video {self.path} (unsupported codec or not a video)")
        self._cap = cap
        self.fps = cap.get(cv2.CAP_PROP_FPS) or None
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.K = _guess_K(K, w, h)
        self.start_ns, self.loop = start_ns, loop

    def __iter__(self) -> Iterator[SourceFrame]:
        import cv2

        t0 = _stamp0(self.start_ns)
        k = 0
        offset_ns = 0
        period = int(1e9 / self.fps) if self.fps else int(1e9 / 30)
        while True:
            last = 0
            while True:
                ok, bgr = self._cap.read()
                if not ok:
                    break
                pos_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
                last = int(pos_ms * 1e6) if pos_ms and pos_ms > 0 else k * period
                yield SourceFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None, self.K, t0 + offset_ns + last,
                                  index=k)
                k += 1
            if not self.loop or k == 0:
                return
            offset_ns += last + period
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)

    def close(self) -> None:
        self._cap.release()


class ImageFolderSource(FrameSource):
    """Images of a folder in name order; stamps ``start_ns + i / fps``."""

    def __init__(self, folder: str | os.PathLike, K: np.ndarray | None = None, fps: float = 30.0,
                 start_ns: int | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"image folder {self.folder} not found")
        self.paths = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {self.folder}")
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.fps, self.start_ns, self._K = fps, start_ns, None if K is None else Intrinsics.from_K(K).K

    def __iter__(self) -> Iterator[SourceFrame]:
        import cv2

        t0 = _stamp0(self.start_ns)
        for k, p in enumerate(self.paths):
            bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"cannot decode image {p}")
            K = _guess_K(self._K, bgr.shape[1], bgr.shape[0])
            yield SourceFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None, K, t0 + int(round(k * 1e9 / self.fps)),
                              index=k)


class BopSource(FrameSource):
    """One scene of a BOP dataset with its depth, K and ground truth (object names where known)."""

    def __init__(self, root: str | os.PathLike, scene_id: int | None = None, split: str = "test",
                 fps: float = 30.0, start_ns: int | None = None, load_depth: bool = True) -> None:
        from rbpose.scene.bop import BopDataset

        self.dataset = BopDataset(root, split)
        sid = self.dataset.scene_ids[0] if scene_id is None else scene_id
        self.scene = self.dataset.scene(sid)
        self.fps, self.start_ns, self.load_depth = fps, start_ns, load_depth

    def __iter__(self) -> Iterator[SourceFrame]:
        t0 = _stamp0(self.start_ns)
        for k, im_id in enumerate(self.scene.image_ids):
            f = self.scene.frame(im_id, load_depth=self.load_depth)
            gt = [(g.name if g.name is not None else f"obj_{g.obj_id:06d}", g.T_cam_obj) for g in f.gt]
            yield SourceFrame(f.rgb, f.depth, f.K, t0 + int(round(k * 1e9 / self.fps)), gt, index=k)


class DeviceSource(FrameSource):
    """A camera by OpenCV device index; stamps are the host clock at capture."""

    def __init__(self, index: int = 0, K: np.ndarray | None = None, width: int | None = None,
                 height: int | None = None, max_frames: int | None = None) -> None:
        import cv2

        K = None if K is None else Intrinsics.from_K(K).K  # refuse a bad K before opening the device
        cap = cv2.VideoCapture(int(index))
        if not cap.isOpened():
            raise FileNotFoundError(f"camera device {index} cannot be opened (no such device or no permission)")
        if width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap = cap
        self.fps = cap.get(cv2.CAP_PROP_FPS) or None
        self._K, self.max_frames = K, max_frames

    def __iter__(self) -> Iterator[SourceFrame]:
        import cv2

        k = 0
        while self.max_frames is None or k < self.max_frames:
            ok, bgr = self._cap.read()
            if not ok:
                return
            stamp = time.time_ns()
            K = _guess_K(self._K, bgr.shape[1], bgr.shape[0])
            yield SourceFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None, K, stamp, index=k)
            k += 1

    def close(self) -> None:
        self._cap.release()


def open_source(spec: str, K: np.ndarray | None = None, **options) -> FrameSource:
    """A :class:`FrameSource` from a spec string (see the module docstring). ``options`` go to the class
    (e.g. ``n_frames``, ``seed``, ``config`` for synth; ``fps``, ``start_ns``, ``loop``)."""
    kind, _, rest = spec.partition(":")
    if kind not in ("synth", "video", "images", "bop", "device", "realsense", "mcap"):
        kind, rest = "", spec
    if kind == "realsense":
        from .realsense import RealSenseSource

        return RealSenseSource(serial=rest or None, **options)
    if kind == "mcap" or (not kind and rest.endswith(".mcap")):
        from .recording import McapSource

        return McapSource(rest, **options)
    if kind == "synth":
        objects = [s for s in rest.split(",") if s]
        if not objects:
            raise ValueError("synth source needs objects, e.g. synth:006_mustard_bottle")
        return SyntheticSource(objects, **options)
    if kind == "device" or (not kind and rest.isdigit()):
        return DeviceSource(int(rest or 0), K=K, **options)
    if kind == "bop":
        path, _, sid = rest.rpartition(":") if rest.rpartition(":")[2].isdigit() else (rest, "", "")
        return BopSource(path, int(sid) if sid else None, **options)
    p = Path(rest)
    if kind == "video":
        return VideoSource(p, K=K, **options)
    if kind == "images":
        return ImageFolderSource(p, K=K, **options)
    # guess from the path
    if p.is_file():
        return VideoSource(p, K=K, **options)
    if p.is_dir():
        if any(p.glob("*/*/scene_camera.json")) or any(p.glob("*/scene_camera.json")) or (
                p / "scene_camera.json").is_file():
            return BopSource(p, **options)
        return ImageFolderSource(p, K=K, **options)
    raise FileNotFoundError(f"frame source {spec!r}: no such file, folder or device "
                            "(use synth:OBJ,..., video:PATH, images:DIR, bop:DIR[:SCENE], device:N, "
                            "realsense:[SERIAL] or mcap:FILE)")
