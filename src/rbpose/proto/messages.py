"""Typed wire messages of rbpose (schema version 1).

Each message is a dataclass with ``encode() -> bytes`` and ``Cls.decode(bytes) -> Cls``. Every field that
travels is declared once, with :func:`rbpose.proto.schema.wire` (type, unit, bounds, array dtype and shape);
encoding, decoding with validation, and the protocol document (``docs/protocol.md``, ``rbpose.proto.document``)
all derive from those declarations. Rules that tie several fields together are each message's ``check``.
``decode`` is safe on untrusted input: it returns a valid message or raises
:class:`rbpose.proto.codec.ProtocolError`. ``MAX_BYTES`` is the size cap of each kind, checked before decoding.

Conventions (see ``rbpose.common.geometry``): quaternions are unit quaternions in **wxyz** order; translations
in metres in the OpenCV camera frame (x right, y down, z forward); ``K`` is the 3×3 pinhole matrix in pixels;
stamps are integer nanoseconds (capture stamps from the camera's clock, ``*_ns`` publish stamps from
``time.time_ns()``); covariances are 6×6 over (x, y, z, rx, ry, rz) in m² / rad², row-major, as in ROS
``PoseWithCovariance``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .camera import Intrinsics
from .codec import ProtocolError, Reader, pack, unpack
from .schema import ID_PATTERN, U63, decode_fields, encode_fields, wire

__all__ = [
    "MAX_IMAGE_SIDE",
    "MAX_PARTICLES",
    "MAX_SUPPORT",
    "MAX_TOP_K",
    "TRACK_STATUSES",
    "compact_support",
    "expand_support",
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

_ID = ID_PATTERN
MAX_IMAGE_SIDE = 4096
MAX_PARTICLES = 4096
MAX_SUPPORT = 65536
MAX_TOP_K = 64
MAX_CODEBOOK = 1 << 20
MAX_SPARSE = 1 << 22  # kept entries of a sparse score reply
MAX_SPARSE_CELLS = 1 << 25  # N · S a sparse score reply may describe (what a 64 MiB dense one could carry)
TRACK_STATUSES = ("initialising", "ok", "stale", "lost")
QUAT_TOL = 1e-3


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
    """Base of all wire messages: ``encode`` / ``decode`` with a per-kind size cap; the fields are the
    subclass's :func:`~rbpose.proto.schema.wire` declarations."""

    KIND: ClassVar[str] = ""
    MAX_BYTES: ClassVar[int] = 1 << 16
    KEY: ClassVar[str] = ""  # the key expression it travels on (for the protocol document)

    def to_wire(self) -> dict[str, Any]:
        return encode_fields(self)

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        """Rules that tie fields together, on the decoded values ``v`` (raise ``r.err(field, problem)``)."""
        return v

    @classmethod
    def from_reader(cls, r: Reader):
        return cls(**cls.check(decode_fields(cls, r), r))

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


def _id(doc: str, **kw: Any) -> Any:
    return wire("id", doc, **kw)


def _stamp(doc: str, **kw: Any) -> Any:
    return wire("int", doc, unit="ns", lo=0, hi=U63, **kw)


def _camera_matrix() -> Any:
    return wire("array", "3×3 pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: fx, fy > 0, zero skew",
                unit="px", dtype="<f8", accept=("<f4",), shape=(3, 3), copy=True)


def _checked_K(v: dict[str, Any], r: Reader) -> None:
    try:
        v["K"] = Intrinsics.from_K(v["K"]).K
    except ValueError as exc:
        raise r.err("K", str(exc)) from None


@dataclass
class Frame(Message):
    """One camera image. ``data`` is raw RGB8 (``height·width·3`` bytes, row-major) or a JPEG.

    ``depth`` (optional): (height, width) float32 metres, 0 = no reading.
    """

    KIND: ClassVar[str] = "frame"
    KEY: ClassVar[str] = "rbpose/@v1/cam/<camera>/frame"
    MAX_BYTES: ClassVar[int] = 64 << 20
    ENCODINGS: ClassVar[tuple[str, ...]] = ("rgb8", "jpeg")

    camera: str = _id("camera id")
    frame_id: int = wire("int", "frame number, increasing per camera", lo=0, hi=U63)
    stamp_ns: int = _stamp("capture time (the camera's clock)")
    K: np.ndarray = _camera_matrix()
    width: int = wire("int", "image width", unit="px", lo=1, hi=MAX_IMAGE_SIDE)
    height: int = wire("int", "image height", unit="px", lo=1, hi=MAX_IMAGE_SIDE)
    encoding: str = wire("text", "pixel encoding", choices=("rgb8", "jpeg"))
    data: bytes = wire("bytes", "rgb8: height·width·3 bytes, row-major RGB; jpeg: a JPEG stream", max_len=64 << 20)
    depth: np.ndarray | None = wire("array", "depth image, 0 = no reading, never negative", unit="m", dtype="<f4",
                                    shape=("height", "width"), optional=True)
    publish_ns: int = _stamp("publication time (time.time_ns of the publisher)", default=0)

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        h, w, data = v["height"], v["width"], v["data"]
        if v["encoding"] == "rgb8" and len(data) != w * h * 3:
            raise r.err("data", f"h*w*c = {h}*{w}*3 = {h * w * 3} != {len(data)} bytes")
        if v["encoding"] == "jpeg" and not data.startswith(b"\xff\xd8"):
            raise r.err("data", "not a JPEG stream (missing SOI marker)")
        if v["depth"] is not None and (v["depth"] < 0).any():
            raise r.err("depth", "negative depth")
        _checked_K(v, r)
        return v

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

    @property
    def intrinsics(self) -> Intrinsics:
        """The camera of this frame (``K`` and the image size)."""
        return Intrinsics.from_K(self.K, self.width, self.height)

    def info(self) -> FrameInfo:
        """The small notice announcing this frame (no pixels)."""
        return FrameInfo(self.camera, self.frame_id, self.stamp_ns, self.K, self.width, self.height, self.publish_ns)


@dataclass
class FrameInfo(Message):
    """Notice that a frame exists (for filters): everything but the pixels."""

    KIND: ClassVar[str] = "frame_info"
    KEY: ClassVar[str] = "rbpose/@v1/cam/<camera>/info"
    MAX_BYTES: ClassVar[int] = 4096

    camera: str = _id("camera id")
    frame_id: int = wire("int", "frame number of the frame it announces", lo=0, hi=U63)
    stamp_ns: int = _stamp("capture time (the camera's clock)")
    K: np.ndarray = _camera_matrix()
    width: int = wire("int", "image width", unit="px", lo=1, hi=MAX_IMAGE_SIDE)
    height: int = wire("int", "image height", unit="px", lo=1, hi=MAX_IMAGE_SIDE)
    publish_ns: int = _stamp("publication time of the frame", default=0)

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        _checked_K(v, r)
        return v

    @property
    def intrinsics(self) -> Intrinsics:
        """The camera of this frame (``K`` and the image size)."""
        return Intrinsics.from_K(self.K, self.width, self.height)


@dataclass
class ObjectPose:
    """Ground-truth pose of one object in a synthetic frame (not a message on its own)."""

    object: str
    quaternion_wxyz: np.ndarray
    translation_m: np.ndarray
    visib_fract: float = 1.0


@dataclass
class GroundTruthWire(Message):
    """How :class:`GroundTruth` travels: parallel lists, one entry per object."""

    KIND: ClassVar[str] = "ground_truth"
    KEY: ClassVar[str] = "rbpose/@v1/cam/<camera>/gt"
    MAX_BYTES: ClassVar[int] = 1 << 16

    camera: str = _id("camera id")
    frame_id: int = wire("int", "frame number", lo=0, hi=U63)
    stamp_ns: int = _stamp("capture time")
    objects: list[str] = wire("names", "object names, one per annotated object", max_len=256)
    quaternions: np.ndarray = wire("array", "unit rotations, wxyz, object to camera", dtype="<f8",
                                   shape=("len:objects", 4))
    translations: np.ndarray = wire("array", "object origins in the camera frame", unit="m", dtype="<f8",
                                    shape=("len:objects", 3))
    visib_fract: np.ndarray = wire("array", "visible fraction of each object, in [0, 1]", dtype="<f8",
                                   shape=("len:objects",))

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        for i in range(len(v["objects"])):
            _check_quaternion(r, f"quaternions[{i}]", v["quaternions"][i])
        if ((v["visib_fract"] < 0) | (v["visib_fract"] > 1)).any():
            raise r.err("visib_fract", "must lie in [0, 1]")
        return v


@dataclass
class GroundTruth(Message):
    """Ground truth of one synthetic frame, published by the synthetic camera beside the frame
    (its wire fields: :class:`GroundTruthWire`)."""

    KIND: ClassVar[str] = "ground_truth"
    KEY: ClassVar[str] = GroundTruthWire.KEY
    MAX_BYTES: ClassVar[int] = GroundTruthWire.MAX_BYTES
    WIRE: ClassVar[type[Message]] = GroundTruthWire

    camera: str
    frame_id: int
    stamp_ns: int
    objects: list[ObjectPose] = dataclasses.field(default_factory=list)

    def to_wire(self) -> dict[str, Any]:
        o = self.objects
        return GroundTruthWire(
            self.camera, self.frame_id, self.stamp_ns, [p.object for p in o],
            np.array([p.quaternion_wxyz for p in o], np.float64).reshape(-1, 4),
            np.array([p.translation_m for p in o], np.float64).reshape(-1, 3),
            np.array([p.visib_fract for p in o], np.float64),
        ).to_wire()

    @classmethod
    def from_reader(cls, r: Reader) -> GroundTruth:
        w = GroundTruthWire.from_reader(r)
        poses = [ObjectPose(n, w.quaternions[i].astype(np.float64), w.translations[i].copy(), float(w.visib_fract[i]))
                 for i, n in enumerate(w.objects)]
        return cls(w.camera, w.frame_id, w.stamp_ns, poses)


@dataclass
class ScoreRequest(Message):
    """Score N particle translations of one track on one frame against an object's rotation codebook.

    ``translations``: (N, 3) float32 metres, camera frame, z > 0. ``support``: (S,) int32 codebook indices whose
    similarities are wanted per particle, or None. ``all_rotations``: reply with the full (N, M) similarity
    matrix instead of a support set. ``top_k``: per-particle global top-k entries to return (0..64).
    ``reduction``: "support_topk" (support sims + top-k + best) or "best" (only the per-particle best).
    """

    KIND: ClassVar[str] = "score_request"
    KEY: ClassVar[str] = "rbpose/@v1/gpu/<worker>/score (query)"
    MAX_BYTES: ClassVar[int] = 1 << 20
    REDUCTIONS: ClassVar[tuple[str, ...]] = ("support_topk", "best")

    request_id: int = wire("int", "the client's id of this request, echoed by the reply", lo=0, hi=U63)
    track: str = _id("track id")
    object: str = _id("object name (a model the worker serves)")
    camera: str = _id("camera id of the frame")
    frame_id: int = wire("int", "the frame to crop (kept by the worker for a few frames)", lo=0, hi=U63)
    translations: np.ndarray = wire("array", "particle translations, camera frame, z > 0", unit="m", dtype="<f4",
                                    shape=("N", 3), max_dims=((0, MAX_PARTICLES),))
    support: np.ndarray | None = wire("array", "codebook indices whose similarities are wanted", dtype="<i4",
                                      shape=("S",), max_dims=((0, MAX_SUPPORT),), optional=True)
    all_rotations: bool = wire("bool", "reply with all M codebook similarities per particle", default=False)
    top_k: int = wire("int", "per-particle global top-k entries wanted", lo=0, hi=MAX_TOP_K, default=8)
    reduction: str = wire("text", "what the reply carries", choices=("support_topk", "best"), default="support_topk")
    sent_ns: int = _stamp("when the request was sent", default=0)
    keep_within: float = wire("float", "w > 0: a sparse reply, only the support similarities whose x = 1 − S/S_max "
                              "is within √(x*² + w²) (x* of the best support entry), and each particle's 4 best; "
                              "0: all of them", lo=0.0, hi=2.0, default=0.0, since=2)
    refine_from: np.ndarray | None = wire("array", "a pose T_cam_obj (mesh origin) to refine on this frame with the "
                                          "region-based refiner (docs/algorithm.md §15); the reply carries the "
                                          "result", unit="m", dtype="<f8", shape=(4, 4), optional=True, since=2)
    on_surface: bool = wire("bool", "when the frame has depth, first move each translation along its camera ray "
                            "onto the observed surface, the object's reference point behind it (docs/algorithm.md "
                            "§18.5); the reply's translations are the ones scored", default=False, since=5)

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        T = v["refine_from"]
        if T is not None and (not np.all(np.isfinite(T)) or T[2, 3] <= 0
                              or np.abs(T[:3, :3] @ T[:3, :3].T - np.eye(3)).max() > 1e-3):
            raise r.err("refine_from", "must be a finite rigid pose in front of the camera")
        t, s = v["translations"], v["support"]
        if t.shape[0] == 0:
            raise r.err("translations", "no particles (N = 0)")
        if (t[:, 2] <= 0).any():
            raise r.err("translations", "depth z must be positive")
        if s is not None and s.size and (s.min() < 0 or s.max() >= MAX_CODEBOOK):
            raise r.err("support", "codebook index out of range")
        return v


KEPT_PER_ROW = 4
"""A sparse reply keeps at least this many of each particle's best support similarities."""

DROPPED_SIMILARITY = -1.0
"""What a support similarity left out of a sparse reply reads back as (likelihood 0 under any σ)."""


def sparse_floor(s_max: float, support_max: float, keep_within: float) -> float:
    """The lowest support similarity a sparse reply keeps: with x = 1 − S / ``s_max`` (the relative distance the
    filter's likelihood sees) and x* that of the best support entry ``support_max``, entries with
    x ≤ √(x*² + w²) (w = ``keep_within``): within w of the best when the support holds the frame's best, and
    always within the same likelihood ratio of the best support entry (docs/algorithm.md §8.1)."""
    x_star = max(0.0, 1.0 - support_max / s_max)
    return float(s_max * (1.0 - np.sqrt(x_star * x_star + keep_within * keep_within)))


def compact_support(sims: np.ndarray, s_max: float, keep_within: float) -> dict[str, Any] | None:
    """The sparse form of support similarities ``sims`` (N, S) float16 for a :class:`ScoreReply`, ``s_max`` the
    reply's best similarity anywhere: the entries at or above :func:`sparse_floor` and each row's
    :data:`KEPT_PER_ROW` best, row by row in column order. Returns the reply fields ``support_size``,
    ``kept_counts`` (N,) uint16, ``kept_cols`` (nnz,) uint16, ``kept_sims`` (nnz,) float16; None when that
    would not be smaller than ``sims`` itself (half kept or more)."""
    sims = np.asarray(sims)
    n, s = sims.shape
    if s > MAX_SUPPORT:
        raise ValueError(f"a support of {s} columns is beyond the sparse form's {MAX_SUPPORT}")
    support_max = float(sims.max()) if sims.size else s_max
    keep = sims >= np.float16(sparse_floor(s_max, support_max, keep_within))
    k = min(KEPT_PER_ROW, s)
    if k:
        best = np.argpartition(sims, s - k, axis=1)[:, s - k:] if k < s else np.broadcast_to(np.arange(s), (n, s))
        keep[np.arange(n)[:, None], best] = True
    rows, cols = np.nonzero(keep)
    if 2 * rows.size >= sims.size:
        return None
    return {"support_size": s, "kept_counts": np.bincount(rows, minlength=n).astype(np.uint16),
            "kept_cols": cols.astype(np.uint16), "kept_sims": sims[rows, cols].astype(np.float16)}


def expand_support(support_size: int, counts: np.ndarray, cols: np.ndarray, sims: np.ndarray) -> np.ndarray:
    """The (N, S) float16 matrix of a sparse reply (:func:`compact_support`), left-out entries
    :data:`DROPPED_SIMILARITY`."""
    dense = np.full((counts.shape[0], support_size), DROPPED_SIMILARITY, np.float16)
    dense[np.repeat(np.arange(counts.shape[0]), counts.astype(np.int64)), cols] = sims
    return dense


@dataclass
class ScoreReply(Message):
    """Similarities for a :class:`ScoreRequest`, or an error (``ok`` False, ``error`` says why).

    ``support_sims`` (N, S) float16 on the request's support (or (N, M) for ``all_rotations``);
    ``top_idx`` (N, k) int32 and ``top_sims`` (N, k) float16: per-particle global top-k; ``best`` (N,) float32:
    per-particle best similarity over the whole codebook; ``timings_ms``: queue, crop, encode, compare, total.

    A sparse reply (the request's ``keep_within`` > 0) travels as ``support_size`` + ``kept_*``
    (:func:`compact_support`) instead of ``support_sims``; decoding expands it, so a decoded reply always has
    ``support_sims`` (left-out entries :data:`DROPPED_SIMILARITY`) and no ``kept_*``.
    """

    KIND: ClassVar[str] = "score_reply"
    KEY: ClassVar[str] = "rbpose/@v1/gpu/<worker>/score (reply)"
    MAX_BYTES: ClassVar[int] = 64 << 20

    request_id: int = wire("int", "the request's id", lo=0, hi=U63)
    track: str = _id("track id")
    frame_id: int = wire("int", "the request's frame", lo=0, hi=U63)
    ok: bool = wire("bool", "scored (true) or refused (false, see error)")
    error: str | None = wire("text", "why the request was refused (ok false)", max_len=1000, optional=True)
    support_sims: np.ndarray | None = wire("array", "cosine similarities on the request's support (absent in a "
                                           "sparse reply)", dtype="<f2", shape=("N", None), when="ok",
                                           optional=True)
    top_idx: np.ndarray | None = wire("array", "per-particle global top-k codebook indices", dtype="<i4",
                                      shape=("N", "k"), max_dims=((1, MAX_TOP_K),), when="ok")
    top_sims: np.ndarray | None = wire("array", "their similarities", dtype="<f2", shape=("N", "k"), when="ok")
    best: np.ndarray | None = wire("array", "per-particle best similarity over the whole codebook", dtype="<f4",
                                   shape=("N",), max_dims=((0, MAX_PARTICLES),), when="ok")
    timings_ms: dict[str, float] = wire("float_map", "queue, crop, encode, compare, total", unit="ms",
                                        default_factory=dict)
    batch_rois: int = wire("int", "RoIs in the batch this request was scored in", lo=0, hi=1 << 24, default=0)
    worker: str = wire("text", "the worker's id", max_len=64, default="")
    support_size: int | None = wire("int", "sparse reply: S, the support's size", lo=1, hi=MAX_SUPPORT, when="ok",
                                    optional=True, since=2)
    kept_counts: np.ndarray | None = wire("array", "sparse reply: support similarities kept per particle",
                                          dtype="<u2", shape=("N",), when="ok", optional=True, since=2)
    kept_cols: np.ndarray | None = wire("array", "sparse reply: their support columns, particle by particle",
                                        dtype="<u2", shape=("nnz",), max_dims=((0, MAX_SPARSE),), when="ok",
                                        optional=True, since=2)
    kept_sims: np.ndarray | None = wire("array", "sparse reply: their similarities", dtype="<f2", shape=("nnz",),
                                        when="ok", optional=True, since=2)
    refined: np.ndarray | None = wire("array", "the request's refine_from pose after region-based refinement on "
                                      "the frame (absent: not asked, or the object has no viewpoint model yet)",
                                      unit="m", dtype="<f8", shape=(4, 4), when="ok", optional=True, since=2)
    refined_contour: float = wire("float", "share of the refined pose's contour lines that found the image's "
                                  "contour within 2 px (0..1)", lo=0.0, hi=1.0, default=0.0, since=2)
    refine_available: bool = wire("bool", "refine_from was asked and the worker has the object's viewpoint model "
                                  "(refined absent then: the refinement did not converge)", default=False, since=2)
    depth_scores: np.ndarray | None = wire("array", "per-particle agreement (0..1) of the frame's depth with the "
                                           "particle's best codebook view (docs/algorithm.md §18); -1: no depth "
                                           "reading in its RoI; absent: the frame has no depth", dtype="<f4",
                                           shape=("N",), when="ok", optional=True, since=4)
    translations: np.ndarray | None = wire("array", "the translations scored, when the request asked for them on "
                                           "the observed surface and the frame has depth (absent: the request's)",
                                           unit="m", dtype="<f4", shape=("N", 3), when="ok", optional=True, since=5)

    def __post_init__(self) -> None:
        if self.timings_ms is None:
            self.timings_ms = {}

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        if not v["ok"]:
            if v["error"] is None:
                raise r.err("error", "missing")
            return v
        T = v["refined"]
        if T is not None and not np.all(np.isfinite(T)):
            raise r.err("refined", "not finite")
        n = v["best"].shape[0]
        sparse = [name for name in ("support_size", "kept_counts", "kept_cols", "kept_sims") if v[name] is not None]
        if sparse:
            cls._expand(v, r, n, sparse)
        elif v["support_sims"] is None:
            raise r.err("support_sims", "missing (and no sparse form)")
        if v["support_sims"].shape[0] != n:
            raise r.err("support_sims", f"dimension 0 is {v['support_sims'].shape[0]}, expected {n}")
        top_idx = v["top_idx"]
        if top_idx.size and (top_idx.min() < 0 or top_idx.max() >= MAX_CODEBOOK):
            raise r.err("top_idx", "codebook index out of range")
        for name in ("best", "support_sims", "top_sims"):
            a = v[name]
            if a.size and (np.abs(a.astype(np.float32)) > 1.001).any():
                raise r.err(name, "cosine similarity outside [-1, 1]")
        d = v["depth_scores"]
        if d is not None:
            if d.shape[0] != n:
                raise r.err("depth_scores", f"dimension 0 is {d.shape[0]}, expected {n}")
            if ((d > 1.0) | ((d < 0.0) & (d != -1.0))).any():
                raise r.err("depth_scores", "outside [0, 1] (and not -1, no reading)")
        t = v["translations"]
        if t is not None:
            if t.shape[0] != n:
                raise r.err("translations", f"dimension 0 is {t.shape[0]}, expected {n}")
            if (t[:, 2] <= 0).any():
                raise r.err("translations", "depth z must be positive")
        return v

    @staticmethod
    def _expand(v: dict[str, Any], r: Reader, n: int, present: list[str]) -> None:
        """Check the sparse fields of ``v`` and replace them by the dense ``support_sims``."""
        if v["support_sims"] is not None:
            raise r.err("support_sims", "given together with the sparse form")
        for name in ("support_size", "kept_counts", "kept_cols", "kept_sims"):
            if name not in present:
                raise r.err(name, "missing from a sparse reply")
        s, counts, cols = v["support_size"], v["kept_counts"], v["kept_cols"]
        if counts.shape[0] != n:
            raise r.err("kept_counts", f"dimension 0 is {counts.shape[0]}, expected {n}")
        if n * s > MAX_SPARSE_CELLS:
            raise r.err("support_size", f"{n} x {s} similarities exceed the {MAX_SPARSE_CELLS} a reply may describe")
        if int(counts.sum(dtype=np.int64)) != cols.shape[0]:
            raise r.err("kept_counts", f"sum to {int(counts.sum(dtype=np.int64))}, {cols.shape[0]} kept entries sent")
        if cols.size and int(cols.max()) >= s:
            raise r.err("kept_cols", f"column {int(cols.max())} outside the support of {s}")
        v["support_sims"] = expand_support(s, counts, cols, v["kept_sims"])
        for name in ("support_size", "kept_counts", "kept_cols", "kept_sims"):
            v[name] = None

    @classmethod
    def failure(cls, request_id: int, track: str, frame_id: int, error: str, worker: str = "") -> ScoreReply:
        return cls(request_id, track, frame_id, ok=False, error=error[:1000], worker=worker)


@dataclass
class TrackCommand(Message):
    """Start, stop or reset a track. A start needs ``object`` and ``camera``; it may carry an initial 2D box
    ``bbox`` (x, y, w, h) pixels, or an initial pose (``quaternion_wxyz`` + ``translation_m``); with neither,
    the filter runs a detector-free global search. ``params``: per-track filter parameter overrides.
    ``image_size`` (width, height), when given, lets the box be checked against the image.
    """

    KIND: ClassVar[str] = "track_command"
    KEY: ClassVar[str] = "rbpose/@v1/track/<track>/cmd"
    MAX_BYTES: ClassVar[int] = 1 << 14
    ACTIONS: ClassVar[tuple[str, ...]] = ("start", "stop", "reset")

    action: str = wire("text", "what to do", choices=("start", "stop", "reset"))
    track: str = _id("track id")
    object: str | None = _id("object name (required to start)", optional=True)
    camera: str | None = _id("camera id (required to start)", optional=True)
    bbox: tuple[float, float, float, float] | None = wire(
        "array", "initial 2D box (x, y, w, h), top-left corner and size, w, h > 0", unit="px", dtype="<f8",
        shape=(4,), optional=True)
    quaternion_wxyz: np.ndarray | None = wire("array", "initial rotation (unit, wxyz; with translation_m)",
                                              dtype="<f8", shape=(4,), optional=True)
    translation_m: np.ndarray | None = wire("array", "initial translation, camera frame, z > 0 (with "
                                            "quaternion_wxyz)", unit="m", dtype="<f8", shape=(3,), optional=True,
                                            copy=True)
    image_size: tuple[int, int] | None = wire("int_pair", "[width, height] of the camera's images (checks the box)",
                                              unit="px", hi=MAX_IMAGE_SIDE, optional=True)
    params: dict[str, float] | None = wire("float_map", "filter parameter overrides for this track",
                                           optional=True)
    stamp_ns: int = _stamp("when the command was issued (with seq: tells a repeat from a new command)", default=0)
    seq: int = wire("int", "the issuer's command counter", lo=0, hi=U63, default=0)

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        if v["action"] == "start" and (v["object"] is None or v["camera"] is None):
            raise r.err("object" if v["object"] is None else "camera", "required to start a track")
        if v["bbox"] is not None:
            v["bbox"] = _check_box(r, v["bbox"], *(v["image_size"] or (None, None)))
        q, t = v["quaternion_wxyz"], v["translation_m"]
        if (q is None) != (t is None):
            raise r.err("quaternion_wxyz" if q is None else "translation_m", "a pose needs both R and t")
        if q is not None:
            v["quaternion_wxyz"] = _check_quaternion(r, "quaternion_wxyz", q)
            if t[2] <= 0:
                raise r.err("translation_m", "object must be in front of the camera (z > 0)")
        return v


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
    KEY: ClassVar[str] = "rbpose/@v1/track/<track>/pose"
    MAX_BYTES: ClassVar[int] = 1 << 16

    track: str = _id("track id")
    object: str = _id("object name")
    camera: str = _id("camera id")
    frame_id: int = wire("int", "the frame this estimate is for", lo=0, hi=U63)
    stamp_ns: int = _stamp("that frame's capture time")
    quaternion_wxyz: np.ndarray = wire("array", "rotation object → camera, unit, wxyz", dtype="<f8", shape=(4,))
    translation_m: np.ndarray = wire("array", "the object's origin in the camera frame", unit="m", dtype="<f8",
                                     shape=(3,), copy=True)
    covariance: np.ndarray = wire("array", "symmetric, over (x, y, z, rx, ry, rz), row-major", unit="m², rad²",
                                  dtype="<f8", shape=(6, 6), copy=True)
    confidence: float = wire("float", "best similarity of the frame", lo=-1.001, hi=1.001)
    status: str = wire("text", "the track's status", choices=TRACK_STATUSES)
    publish_ns: int = _stamp("publication time", default=0)
    latency_ms: dict[str, float] = wire("float_map", "total, frame_in, score_roundtrip, worker_*, filter", unit="ms",
                                        default_factory=dict)
    modes: np.ndarray | None = wire("array", "alternative rotation modes (unit, wxyz)", dtype="<f8",
                                    shape=(None, 4), max_dims=((0, 64),), optional=True)
    filter_id: str = wire("text", "the filter worker that published it", max_len=64, default="")
    refined: bool = wire("bool", "the pose was refined on this frame's image and agreed with the filter "
                         "(docs/algorithm.md §15.4)", default=False, since=2)
    n_particles: int = wire("int", "particles scored for this frame, the compute budget's choice (docs/algorithm.md "
                            "§16); 0: not said", lo=0, hi=1 << 20, default=0, since=3)
    budget_ms: float = wire("float", "the scoring round trip the budget aimed at (fraction × camera period); 0: no "
                            "budget", unit="ms", lo=0.0, hi=1e6, default=0.0, since=3)
    depth_agreement: float = wire("float", "the depth agreement of the track's last measured frame: its particles' "
                                  "weighted depth score (docs/algorithm.md §18.2); -1: no depth", lo=-1.0, hi=1.0,
                                  default=-1.0, since=4)
    ambiguity: float = wire("float", "the rotation posterior's mass farther than 30° from the reported rotation, "
                            "symmetric twins excepted (docs/algorithm.md §10.2); -1: not said", lo=-1.0, hi=1.0,
                            default=-1.0, since=6)

    def __post_init__(self) -> None:
        if self.latency_ms is None:
            self.latency_ms = {}

    @classmethod
    def check(cls, v: dict[str, Any], r: Reader) -> dict[str, Any]:
        v["quaternion_wxyz"] = _check_quaternion(r, "quaternion_wxyz", v["quaternion_wxyz"])
        if not np.allclose(v["covariance"], v["covariance"].T, atol=1e-9, rtol=1e-6):
            raise r.err("covariance", "not symmetric")
        return v

    def matrix(self) -> np.ndarray:
        """The pose as a (4, 4) ``T_cam_obj`` matrix (metres): ``[[R, t], [0, 1]]`` with R from the unit wxyz
        quaternion. Written out here because ``proto`` is the bottom layer and imports nothing of the project;
        ``tests/proto/test_messages.py`` checks it against :func:`rbpose.common.geometry.quaternion_to_matrix`."""
        w, x, y, z = np.asarray(self.quaternion_wxyz, np.float64) / np.linalg.norm(self.quaternion_wxyz)
        T = np.eye(4)
        T[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        T[:3, 3] = self.translation_m
        return T


@dataclass
class WorkerStatus(Message):
    """1 Hz health and load report of a GPU worker."""

    KIND: ClassVar[str] = "worker_status"
    KEY: ClassVar[str] = "rbpose/@v1/gpu/<worker>/status"
    MAX_BYTES: ClassVar[int] = 1 << 16

    worker: str = _id("worker id")
    device: str = wire("text", "compute device (cpu, cuda:0, ...)", max_len=128)
    dtype: str = wire("text", "encoder precision (float32, bfloat16, ...)", max_len=32)
    objects: list[str] = wire("names", "objects it serves")
    cameras: list[str] = wire("names", "cameras whose frames it holds")
    queue_depth: int = wire("int", "requests not yet answered (waiting, being scored, not yet taken in)", lo=0)
    rois_per_s: float = wire("float", "RoIs scored per second (last 5 s)", lo=0)
    mean_batch_rois: float = wire("float", "mean RoIs per batch (last 5 s)", lo=0)
    max_batch_rois: int = wire("int", "largest batch (last 5 s)", lo=0)
    requests_per_s: float = wire("float", "requests scored per second (last 5 s)", lo=0)
    uptime_s: float = wire("float", "seconds since start", unit="s", lo=0)
    stamp_ns: int = _stamp("when the report was made")
    counters: dict[str, float] = wire("float_map", "requests, replies, errors, frames, bad inputs by kind",
                                      max_len=64, default_factory=dict)

    def __post_init__(self) -> None:
        if self.counters is None:
            self.counters = {}


@dataclass
class TrackList(Message):
    """Reply of a filter's ``tracks`` queryable: the tracks it hosts and their last status."""

    KIND: ClassVar[str] = "track_list"
    KEY: ClassVar[str] = "rbpose/@v1/filter/<filter>/tracks (reply)"
    MAX_BYTES: ClassVar[int] = 1 << 20

    filter_id: str = _id("the filter worker")
    tracks: list[dict[str, str]] = wire("records", "the tracks it hosts", max_len=4096,
                                        record_keys=("track", "object", "camera", "status"), default_factory=list)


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
