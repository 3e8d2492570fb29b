"""rbpose.proto — the wire protocol: versioned key expressions, typed messages, the one codec.

``keys`` builds every key expression; ``messages`` defines the typed messages; ``codec`` packs and
validates them; ``camera`` is the camera model (:class:`Intrinsics`, the one validation of a ``K``).
Decoding untrusted bytes returns a message or raises :class:`ProtocolError`.
"""

from . import keys
from .camera import Intrinsics, check_K
from .codec import ProtocolError
from .messages import (
    ALL_MESSAGES,
    Frame,
    FrameInfo,
    GroundTruth,
    ObjectPose,
    PoseEstimate,
    ScoreReply,
    ScoreRequest,
    TrackCommand,
    TrackList,
    WorkerStatus,
    compact_support,
)

__all__ = [
    "keys",
    "Intrinsics",
    "check_K",
    "ProtocolError",
    "ALL_MESSAGES",
    "Frame",
    "FrameInfo",
    "GroundTruth",
    "ObjectPose",
    "PoseEstimate",
    "ScoreReply",
    "ScoreRequest",
    "TrackCommand",
    "TrackList",
    "WorkerStatus",
    "compact_support",
]
