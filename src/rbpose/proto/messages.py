"""Typed wire messages of rbpose (schema version 1).

Each message is a frozen-ish dataclass with ``encode() -> bytes`` and ``Cls.decode(bytes) -> Cls``.
``decode`` is safe on untrusted input: it returns a valid message or raises
:class:`rbpose.proto.codec.ProtocolError`. ``MAX_BYTES`` is the size cap of each kind, checked before decoding.

Conventions (see ``rbpose.common.geometry``): quaternions are unit quaternions in **wxyz** order; translations
in metres in the OpenCV camera frame (x right, y down, z forward); ``K`` is the 3×3 pinhole matrix in pixels;
stamps are integer nanoseconds (capture stamps from the camera's clock, ``*_ns`` publish stamps from
``time.time_ns()``); covariances are 6×6 over (x, y, z, rx, ry, rz) in m² / rad², row-major, as in ROS
``PoseWithCovariance``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .codec import ProtocolError, Reader, array_to_wire, pack, unpack

__all__ = [
    "MAX_IMAGE_SIDE",
    "MAX_PARTICLES",
    "MAX_SUPPORT",
    "MAX_TOP_K",
    "TRACK_STATUSES",
    "Frame",
    "FrameInfo",
    "GroundTruth",
    "ObjectPose",
    "ScoreRequest",
    "ScoreReply",
    "TrackCommand",
    "PoseEstimate",
    "WorkerStatus",
    "TrackList",
]

_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
MAX_IMAGE_SIDE = 4096
MAX_PARTICLES = 4096
MAX_SUPPORT = 65536
MAX_TOP_K = 64
MAX_CODEBOOK = 1 << 20
TRACK_STATUSES = ("initialising", "ok", "stale", "lost")
QUAT_TOL = 1e-3


def _check_K(r: Reader, field_name: str = "K") -> np.ndarray:
    K = r.array(field_name, dtypes={"<f8", "<f4"}, shape=(3, 3)).astype(np.float64)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0 or K[1, 0] or K[2, 0] or K[2, 1]:
        raise r.err(field_name, "not a pinhole matrix (fx, fy > 0, last row 0 0 1)")
    return K


def _check_quaternion(r: Reader, field_name: str, q: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUAT_TOL:
        raise r.err(field_name, f"not a unit quaternion (norm {n:.6f})")
    return q.astype(np.float64)


def _check_box(r: Reader, box: np.ndarray, width: int | None, height: int | None) -> tuple[float, ...]:
    x, y, w, h = (float(v) for v in box)
    if w <= 0 or h <= 0:
        raise r.err("bbox", f"width and height must be positive, got {w} x {h}")
    if width is not None and height is not None:
        if x < 0 or y < 0 or x + w > width or y + h > height:
            raise r.err("bbox", f"box {x, y, w, h} outside the {width}x{height} image")
    return (x, y, w, h)


class Message:
    """Base of all wire messages: ``encode`` / ``decode`` with a per-kind size cap."""

    KIND: ClassVar[str] = ""
    MAX_BYTES: ClassVar[int] = 1 << 16

    def to_wire(self) -> dict[str, Any]:  # pragma: no cover - overridden
        raise NotImplementedError

    @classmethod
    def from_reader(cls, r: Reader):  # pragma: no cover - overridden
        raise NotImplementedError

    def encode(self) -> bytes:
        d = self.to_wire()
        d["k"] = self.KIND
        d["v"] = 1
        out = pack(d)
        if len(out) > self.MAX_BYTES:
            raise ProtocolError(self.KIND, "<payload>", f"encoded size {len(out)} exceeds cap {self.MAX_BYTES}")
        return out

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview):
        obj = unpack(data, cls.KIND, cls.MAX_BYTES)
        r = Reader(cls.KIND, obj)
        try:
            return cls.from_reader(r)
        except ProtocolError:
            raise
        except Exception as exc:  # any slip in a validator still surfaces as a ProtocolError
            raise ProtocolError(cls.KIND, "<payload>", f"invalid message ({type(exc).__name__}: {exc})") from None


@dataclass
class Frame(Message):
    """One camera image. ``data`` is raw RGB8 (``height·width·3`` bytes, row-major) or a JPEG.

    ``depth`` (optional): (height, width) float32 metres, 0 = no reading.
    """

    KIND: ClassVar[str] = "frame"
    MAX_BYTES: ClassVar[int] = 64 << 20

    camera: str
    frame_id: int
    stamp_ns: int
    K: np.ndarray
    width: int
    height: int
    encoding: str  # "rgb8" | "jpeg"
    data: bytes
    depth: np.ndarray | None = None
    publish_ns: int = 0

    ENCODINGS: ClassVar[tuple[str, ...]] = ("rgb8", "jpeg")

    def to_wire(self) -> dict[str, Any]:
        return {
            "camera": self.camera,
            "frame_id": int(self.frame_id),
            "stamp_ns": int(self.stamp_ns),
            "publish_ns": int(self.publish_ns),
            "K": array_to_wire(self.K, "<f8"),
            "width": int(self.width),
            "height": int(self.height),
            "encoding": self.encoding,
            "data": bytes(self.data),
            "depth": None if self.depth is None else array_to_wire(self.depth, "<f4"),
        }

    @classmethod
    def from_reader(cls, r: Reader) -> Frame:
        width = r.int("width", lo=1, hi=MAX_IMAGE_SIDE)
        height = r.int("height", lo=1, hi=MAX_IMAGE_SIDE)
        encoding = r.str("encoding", choices=cls.ENCODINGS)
        data = r.bytes("data", max_len=cls.MAX_BYTES)
        if encoding == "rgb8" and len(data) != width * height * 3:
            raise r.err("data", f"h*w*c = {height}*{width}*3 = {height * width * 3} != {len(data)} bytes")
        if encoding == "jpeg" and not data.startswith(b"\xff\xd8"):
            raise r.err("data", "not a JPEG stream (missing SOI marker)")
        depth = r.array("depth", dtypes={"<f4"}, shape=(height, width), optional=True)
        if depth is not None and (depth < 0).any():
            raise r.err("depth", "negative depth")
        return cls(
            camera=r.str("camera", pattern=_ID),
            frame_id=r.int("frame_id", lo=0, hi=(1 << 63) - 1),
            stamp_ns=r.int("stamp_ns", lo=0, hi=(1 << 63) - 1),
            publish_ns=r.int("publish_ns", lo=0, hi=(1 << 63) - 1),
            K=_check_K(r),
            width=width,
            height=height,
            encoding=encoding,
            data=data,
            depth=depth,
        )

    @classmethod
    def from_rgb(
        cls,
        camera: str,
        frame_id: int,
        stamp_ns: int,
        K: np.ndarray,
        rgb: np.ndarray,
        *,
        jpeg_quality: int | None = None,
        depth: np.ndarray | None = None,
    ) -> Frame:
        """Build a frame from an (H, W, 3) uint8 RGB array, optionally JPEG-compressed."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        if jpeg_quality is None:
            data, enc = np.ascontiguousarray(rgb).tobytes(), "rgb8"
        else:
            import cv2

            ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:
                raise ValueError("JPEG encoding failed")
            data, enc = buf.tobytes(), "jpeg"
        return cls(camera, frame_id, stamp_ns, np.asarray(K, np.float64), w, h, enc, data, depth)

    def rgb(self) -> np.ndarray:
        """The image as (height, width, 3) uint8 RGB (decoding JPEG if needed)."""
        if self.encoding == "rgb8":
            return np.frombuffer(self.data, np.uint8).reshape(self.height, self.width, 3)
        import cv2

        img = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape[:2] != (self.height, self.width):
            raise ProtocolError(self.KIND, "data", "JPEG does not decode to the announced size")
        return img[:, :, ::-1].copy()

    def info(self) -> FrameInfo:
        """The small notice announcing this frame (no pixels)."""
        return FrameInfo(self.camera, self.frame_id, self.stamp_ns, self.K, self.width, self.height, self.publish_ns)


@dataclass
class FrameInfo(Message):
    """Notice that a frame exists (for filters): everything but the pixels."""

    KIND: ClassVar[str] = "frame_info"
    MAX_BYTES: ClassVar[int] = 4096

    camera: str
    frame_id: int
    stamp_ns: int
    K: np.ndarray
    width: int
    height: int
    publish_ns: int = 0

    def to_wire(self) -> dict[str, Any]:
        return {
            "camera": self.camera,
            "frame_id": int(self.frame_id),
            "stamp_ns": int(self.stamp_ns),
            "publish_ns": int(self.publish_ns),
            "K": array_to_wire(self.K, "<f8"),
            "width": int(self.width),
            "height": int(self.height),
        }

    @classmethod
    def from_reader(cls, r: Reader) -> FrameInfo:
        return cls(
            camera=r.str("camera", pattern=_ID),
            frame_id=r.int("frame_id", lo=0, hi=(1 << 63) - 1),
            stamp_ns=r.int("stamp_ns", lo=0, hi=(1 << 63) - 1),
            K=_check_K(r),
            width=r.int("width", lo=1, hi=MAX_IMAGE_SIDE),
            height=r.int("height", lo=1, hi=MAX_IMAGE_SIDE),
            publish_ns=r.int("publish_ns", lo=0, hi=(1 << 63) - 1),
        )


@dataclass
class ObjectPose:
    """Ground-truth pose of one object in a synthetic frame (not a message on its own)."""

    object: str
    quaternion_wxyz: np.ndarray
    translation_m: np.ndarray
    visib_fract: float = 1.0


@dataclass
class GroundTruth(Message):
    """Ground truth of one synthetic frame, published by the synthetic camera beside the frame."""

    KIND: ClassVar[str] = "ground_truth"
    MAX_BYTES: ClassVar[int] = 1 << 16

    camera: str
    frame_id: int
    stamp_ns: int
    objects: list[ObjectPose] = field(default_factory=list)

    def to_wire(self) -> dict[str, Any]:
        return {
            "camera": self.camera,
            "frame_id": int(self.frame_id),
            "stamp_ns": int(self.stamp_ns),
            "objects": [o.object for o in self.objects],
            "quaternions": array_to_wire(np.array([o.quaternion_wxyz for o in self.objects]).reshape(-1, 4), "<f8"),
            "translations": array_to_wire(np.array([o.translation_m for o in self.objects]).reshape(-1, 3), "<f8"),
            "visib_fract": array_to_wire(np.array([o.visib_fract for o in self.objects], np.float64), "<f8"),
        }

    @classmethod
    def from_reader(cls, r: Reader) -> GroundTruth:
        names = r.obj.get("objects")
        if (
            not isinstance(names, list)
            or len(names) > 256
            or not all(isinstance(n, str) and _ID.match(n) for n in names)
        ):
            raise r.err("objects", "must be a list of at most 256 object names")
        n = len(names)
        q = r.array("quaternions", dtypes={"<f8"}, shape=(n, 4))
        t = r.array("translations", dtypes={"<f8"}, shape=(n, 3))
        vis = r.array("visib_fract", dtypes={"<f8"}, shape=(n,))
        for i in range(n):
            _check_quaternion(r, f"quaternions[{i}]", q[i])
        if ((vis < 0) | (vis > 1)).any():
            raise r.err("visib_fract", "must lie in [0, 1]")
        return cls(
            camera=r.str("camera", pattern=_ID),
            frame_id=r.int("frame_id", lo=0, hi=(1 << 63) - 1),
            stamp_ns=r.int("stamp_ns", lo=0, hi=(1 << 63) - 1),
            objects=[ObjectPose(names[i], q[i].copy(), t[i].copy(), float(vis[i])) for i in range(n)],
        )


@dataclass
class ScoreRequest(Message):
    """Score N particle translations of one track on one frame against an object's rotation codebook.

    ``translations``: (N, 3) float32 metres, camera frame, z > 0. ``support``: (S,) int32 codebook indices whose
    similarities are wanted per particle, or None. ``all_rotations``: reply with the full (N, M) similarity
    matrix instead of a support set. ``top_k``: per-particle global top-k entries to return (0..64).
    ``reduction``: "support_topk" (support sims + top-k + best) or "best" (only the per-particle best).
    """

    KIND: ClassVar[str] = "score_request"
    MAX_BYTES: ClassVar[int] = 1 << 20
    REDUCTIONS: ClassVar[tuple[str, ...]] = ("support_topk", "best")

    request_id: int
    track: str
    object: str
    camera: str
    frame_id: int
    translations: np.ndarray
    support: np.ndarray | None = None
    all_rotations: bool = False
    top_k: int = 8
    reduction: str = "support_topk"
    sent_ns: int = 0

    def to_wire(self) -> dict[str, Any]:
        return {
            "request_id": int(self.request_id),
            "track": self.track,
            "object": self.object,
            "camera": self.camera,
            "frame_id": int(self.frame_id),
            "translations": array_to_wire(self.translations, "<f4"),
            "support": None if self.support is None else array_to_wire(self.support, "<i4"),
            "all_rotations": bool(self.all_rotations),
            "top_k": int(self.top_k),
            "reduction": self.reduction,
            "sent_ns": int(self.sent_ns),
        }

    @classmethod
    def from_reader(cls, r: Reader) -> ScoreRequest:
        t = r.array("translations", dtypes={"<f4"}, shape=(None, 3), max_dims={0: MAX_PARTICLES})
        if t.shape[0] == 0:
            raise r.err("translations", "no particles (N = 0)")
        if (t[:, 2] <= 0).any():
            raise r.err("translations", "depth z must be positive")
        s = r.array("support", dtypes={"<i4"}, shape=(None,), max_dims={0: MAX_SUPPORT}, optional=True)
        if s is not None and s.size and (s.min() < 0 or s.max() >= MAX_CODEBOOK):
            raise r.err("support", "codebook index out of range")
        return cls(
            request_id=r.int("request_id", lo=0, hi=(1 << 63) - 1),
            track=r.str("track", pattern=_ID),
            object=r.str("object", pattern=_ID),
            camera=r.str("camera", pattern=_ID),
            frame_id=r.int("frame_id", lo=0, hi=(1 << 63) - 1),
            translations=t,
            support=s,
            all_rotations=r.bool("all_rotations"),
            top_k=r.int("top_k", lo=0, hi=MAX_TOP_K),
            reduction=r.str("reduction", choices=cls.REDUCTIONS),
            sent_ns=r.int("sent_ns", lo=0, hi=(1 << 63) - 1),
        )


@dataclass
class ScoreReply(Message):
    """Similarities for a :class:`ScoreRequest`, or an error (``ok`` False, ``error`` says why).

    ``support_sims`` (N, S) float16 on the request's support (or (N, M) for ``all_rotations``);
    ``top_idx`` (N, k) int32 and ``top_sims`` (N, k) float16: per-particle global top-k; ``best`` (N,) float32:
    per-particle best similarity over the whole codebook; ``timings_ms``: queue, crop, encode, compare, total.
    """

    KIND: ClassVar[str] = "score_reply"
    MAX_BYTES: ClassVar[int] = 64 << 20

    request_id: int
    track: str
    frame_id: int
    ok: bool
    error: str | None = None
    support_sims: np.ndarray | None = None
    top_idx: np.ndarray | None = None
    top_sims: np.ndarray | None = None
    best: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    batch_rois: int = 0
    worker: str = ""

    @classmethod
    def failure(cls, request_id: int, track: str, frame_id: int, error: str, worker: str = "") -> ScoreReply:
        return cls(request_id, track, frame_id, ok=False, error=error[:1000], worker=worker)

    def to_wire(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "request_id": int(self.request_id),
            "track": self.track,
            "frame_id": int(self.frame_id),
            "ok": bool(self.ok),
            "error": self.error,
            "timings_ms": {k: float(v) for k, v in self.timings_ms.items()},
            "batch_rois": int(self.batch_rois),
            "worker": self.worker,
        }
        if self.ok:
            d["support_sims"] = array_to_wire(self.support_sims, "<f2")
            d["top_idx"] = array_to_wire(self.top_idx, "<i4")
            d["top_sims"] = array_to_wire(self.top_sims, "<f2")
            d["best"] = array_to_wire(self.best, "<f4")
        return d

    @classmethod
    def from_reader(cls, r: Reader) -> ScoreReply:
        ok = r.bool("ok")
        common = dict(
            request_id=r.int("request_id", lo=0, hi=(1 << 63) - 1),
            track=r.str("track", pattern=_ID),
            frame_id=r.int("frame_id", lo=0, hi=(1 << 63) - 1),
            timings_ms=r.float_map("timings_ms") or {},
            batch_rois=r.int("batch_rois", lo=0, hi=1 << 24),
            worker=r.str("worker", max_len=64),
        )
        if not ok:
            return cls(ok=False, error=r.str("error", max_len=1000), **common)
        best = r.array("best", dtypes={"<f4"}, shape=(None,), max_dims={0: MAX_PARTICLES})
        n = best.shape[0]
        sims = r.array("support_sims", dtypes={"<f2"}, shape=(n, None))
        top_idx = r.array("top_idx", dtypes={"<i4"}, shape=(n, None), max_dims={1: MAX_TOP_K})
        top_sims = r.array("top_sims", dtypes={"<f2"}, shape=(n, top_idx.shape[1]))
        if top_idx.size and (top_idx.min() < 0 or top_idx.max() >= MAX_CODEBOOK):
            raise r.err("top_idx", "codebook index out of range")
        for name, a in (("best", best), ("support_sims", sims), ("top_sims", top_sims)):
            if a.size and (np.abs(a.astype(np.float32)) > 1.001).any():
                raise r.err(name, "cosine similarity outside [-1, 1]")
        return cls(ok=True, error=None, support_sims=sims, top_idx=top_idx, top_sims=top_sims, best=best, **common)


@dataclass
class TrackCommand(Message):
    """Start, stop or reset a track. A start needs ``object`` and ``camera``; it may carry an initial 2D box
    ``bbox`` (x, y, w, h) pixels, or an initial pose (``quaternion_wxyz`` + ``translation_m``); with neither,
    the filter runs a detector-free global search. ``params``: per-track filter parameter overrides.
    ``image_size`` (width, height), when given, lets the box be checked against the image.
    """

    KIND: ClassVar[str] = "track_command"
    MAX_BYTES: ClassVar[int] = 1 << 14
    ACTIONS: ClassVar[tuple[str, ...]] = ("start", "stop", "reset")

    action: str
    track: str
    object: str | None = None
    camera: str | None = None
    bbox: tuple[float, float, float, float] | None = None
    quaternion_wxyz: np.ndarray | None = None
    translation_m: np.ndarray | None = None
    image_size: tuple[int, int] | None = None
    params: dict[str, float] | None = None
    stamp_ns: int = 0
    seq: int = 0

    def to_wire(self) -> dict[str, Any]:
        return {
            "action": self.action,
            "track": self.track,
            "object": self.object,
            "camera": self.camera,
            "bbox": None if self.bbox is None else array_to_wire(np.asarray(self.bbox, np.float64), "<f8"),
            "quaternion_wxyz": None if self.quaternion_wxyz is None else array_to_wire(self.quaternion_wxyz, "<f8"),
            "translation_m": None if self.translation_m is None else array_to_wire(self.translation_m, "<f8"),
            "image_size": None if self.image_size is None else [int(v) for v in self.image_size],
            "params": self.params,
            "stamp_ns": int(self.stamp_ns),
            "seq": int(self.seq),
        }

    @classmethod
    def from_reader(cls, r: Reader) -> TrackCommand:
        action = r.str("action", choices=cls.ACTIONS)
        obj = r.str("object", pattern=_ID, optional=True)
        cam = r.str("camera", pattern=_ID, optional=True)
        if action == "start" and (obj is None or cam is None):
            raise r.err("object" if obj is None else "camera", "required to start a track")
        size = r.obj.get("image_size")
        if size is not None:
            if (
                not isinstance(size, list)
                or len(size) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_IMAGE_SIDE for v in size)
            ):
                raise r.err("image_size", "must be [width, height] positive integers")
            size = (size[0], size[1])
        box = r.array("bbox", dtypes={"<f8"}, shape=(4,), optional=True)
        bbox = None if box is None else _check_box(r, box, *(size or (None, None)))
        q = r.array("quaternion_wxyz", dtypes={"<f8"}, shape=(4,), optional=True)
        t = r.array("translation_m", dtypes={"<f8"}, shape=(3,), optional=True)
        if (q is None) != (t is None):
            raise r.err("quaternion_wxyz" if q is None else "translation_m", "a pose needs both R and t")
        if q is not None:
            q = _check_quaternion(r, "quaternion_wxyz", q)
            if t[2] <= 0:
                raise r.err("translation_m", "object must be in front of the camera (z > 0)")
        return cls(
            action=action,
            track=r.str("track", pattern=_ID),
            object=obj,
            camera=cam,
            bbox=bbox,
            quaternion_wxyz=q,
            translation_m=None if t is None else t.astype(np.float64),
            image_size=size,
            params=r.float_map("params"),
            stamp_ns=r.int("stamp_ns", lo=0, hi=(1 << 63) - 1),
            seq=r.int("seq", lo=0, hi=(1 << 63) - 1),
        )


@dataclass
class PoseEstimate(Message):
    """The filter's estimate of one track on one frame.

    ``quaternion_wxyz`` (4,) unit, ``translation_m`` (3,) metres (camera frame, OpenCV axes),
    ``covariance`` (6, 6) over (x, y, z, rx, ry, rz), ``confidence`` = best similarity in [-1, 1],
    ``status`` one of ``TRACK_STATUSES``; ``latency_ms``: breakdown (``total`` from the frame's publication to this
    estimate's, ``frame_in``, ``score_roundtrip``, ``worker_*``, ``filter``; see the README's schema table);
    ``modes`` (K, 4) alternative rotation modes (symmetric objects).
    """

    KIND: ClassVar[str] = "pose_estimate"
    MAX_BYTES: ClassVar[int] = 1 << 16

    track: str
    object: str
    camera: str
    frame_id: int
    stamp_ns: int
    quaternion_wxyz: np.ndarray
    translation_m: np.ndarray
    covariance: np.ndarray
    confidence: float
    status: str
    publish_ns: int = 0
    latency_ms: dict[str, float] = field(default_factory=dict)
    modes: np.ndarray | None = None
    filter_id: str = ""

    def to_wire(self) -> dict[str, Any]:
        return {
            "track": self.track,
            "object": self.object,
            "camera": self.camera,
            "frame_id": int(self.frame_id),
            "stamp_ns": int(self.stamp_ns),
            "publish_ns": int(self.publish_ns),
            "quaternion_wxyz": array_to_wire(self.quaternion_wxyz, "<f8"),
            "translation_m": array_to_wire(self.translation_m, "<f8"),
            "covariance": array_to_wire(self.covariance, "<f8"),
            "confidence": float(self.confidence),
            "status": self.status,
            "latency_ms": {k: float(v) for k, v in self.latency_ms.items()},
            "modes": None if self.modes is None else array_to_wire(self.modes, "<f8"),
            "filter_id": self.filter_id,
        }

    @classmethod
    def from_reader(cls, r: Reader) -> PoseEstimate:
        q = _check_quaternion(r, "quaternion_wxyz", r.array("quaternion_wxyz", dtypes={"<f8"}, shape=(4,)))
        cov = r.array("covariance", dtypes={"<f8"}, shape=(6, 6))
        if not np.allclose(cov, cov.T, atol=1e-9, rtol=1e-6):
            raise r.err("covariance", "not symmetric")
        modes = r.array("modes", dtypes={"<f8"}, shape=(None, 4), max_dims={0: 64}, optional=True)
        return cls(
            track=r.str("track", pattern=_ID),
            object=r.str("object", pattern=_ID),
            camera=r.str("camera", pattern=_ID),
            frame_id=r.int("frame_id", lo=0, hi=(1 << 63) - 1),
            stamp_ns=r.int("stamp_ns", lo=0, hi=(1 << 63) - 1),
            publish_ns=r.int("publish_ns", lo=0, hi=(1 << 63) - 1),
            quaternion_wxyz=q,
            translation_m=r.array("translation_m", dtypes={"<f8"}, shape=(3,)).astype(np.float64),
            covariance=cov.astype(np.float64),
            confidence=r.float("confidence", lo=-1.001, hi=1.001),
            status=r.str("status", choices=TRACK_STATUSES),
            latency_ms=r.float_map("latency_ms") or {},
            modes=modes,
            filter_id=r.str("filter_id", max_len=64),
        )

    def matrix(self) -> np.ndarray:
        """The pose as a (4, 4) ``T_cam_obj`` matrix (metres)."""
        from rbpose.common.geometry import pose_matrix, quaternion_to_matrix

        return pose_matrix(quaternion_to_matrix(self.quaternion_wxyz), self.translation_m)


@dataclass
class WorkerStatus(Message):
    """1 Hz health and load report of a GPU worker."""

    KIND: ClassVar[str] = "worker_status"
    MAX_BYTES: ClassVar[int] = 1 << 16

    worker: str
    device: str
    dtype: str
    objects: list[str]
    cameras: list[str]
    queue_depth: int
    rois_per_s: float
    mean_batch_rois: float
    max_batch_rois: int
    requests_per_s: float
    uptime_s: float
    stamp_ns: int
    counters: dict[str, float] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {
            "worker": self.worker,
            "device": self.device,
            "dtype": self.dtype,
            "objects": list(self.objects),
            "cameras": list(self.cameras),
            "queue_depth": int(self.queue_depth),
            "rois_per_s": float(self.rois_per_s),
            "mean_batch_rois": float(self.mean_batch_rois),
            "max_batch_rois": int(self.max_batch_rois),
            "requests_per_s": float(self.requests_per_s),
            "uptime_s": float(self.uptime_s),
            "stamp_ns": int(self.stamp_ns),
            "counters": {k: float(v) for k, v in self.counters.items()},
        }

    @classmethod
    def from_reader(cls, r: Reader) -> WorkerStatus:
        def names(field_name: str) -> list[str]:
            v = r.obj.get(field_name)
            if not isinstance(v, list) or len(v) > 1024 or not all(isinstance(x, str) and _ID.match(x) for x in v):
                raise r.err(field_name, "must be a list of names")
            return v

        return cls(
            worker=r.str("worker", pattern=_ID),
            device=r.str("device", max_len=128),
            dtype=r.str("dtype", max_len=32),
            objects=names("objects"),
            cameras=names("cameras"),
            queue_depth=r.int("queue_depth", lo=0),
            rois_per_s=r.float("rois_per_s", lo=0),
            mean_batch_rois=r.float("mean_batch_rois", lo=0),
            max_batch_rois=r.int("max_batch_rois", lo=0),
            requests_per_s=r.float("requests_per_s", lo=0),
            uptime_s=r.float("uptime_s", lo=0),
            stamp_ns=r.int("stamp_ns", lo=0),
            counters=r.float_map("counters", max_items=64) or {},
        )


@dataclass
class TrackList(Message):
    """Reply of a filter's ``tracks`` queryable: the tracks it hosts and their last status."""

    KIND: ClassVar[str] = "track_list"
    MAX_BYTES: ClassVar[int] = 1 << 20

    filter_id: str
    tracks: list[dict[str, str]] = field(default_factory=list)  # {track, object, camera, status}

    def to_wire(self) -> dict[str, Any]:
        return {"filter_id": self.filter_id, "tracks": self.tracks}

    @classmethod
    def from_reader(cls, r: Reader) -> TrackList:
        tr = r.obj.get("tracks")
        keys = {"track", "object", "camera", "status"}
        if (
            not isinstance(tr, list)
            or len(tr) > 4096
            or not all(
                isinstance(t, dict) and set(t) == keys and all(isinstance(v, str) and len(v) <= 64 for v in t.values())
                for t in tr
            )
        ):
            raise r.err("tracks", "must be a list of {track, object, camera, status}")
        return cls(filter_id=r.str("filter_id", pattern=_ID), tracks=tr)


ALL_MESSAGES: tuple[type[Message], ...] = (
    Frame,
    FrameInfo,
    GroundTruth,
    ScoreRequest,
    ScoreReply,
    TrackCommand,
    PoseEstimate,
    WorkerStatus,
    TrackList,
)
