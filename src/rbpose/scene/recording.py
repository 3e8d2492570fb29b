"""MCAP recordings of rbpose traffic: the file format, a reader, and :class:`McapSource` (frames to replay).

``rbpose watch --record run.mcap`` writes one MCAP channel per bus key it heard (writer:
:mod:`rbpose.services.tools.record`); ``rbpose camera --source mcap --path run.mcap`` plays the frames back
through this module.

The format (stated once, here):

- **topic** = the Zenoh key without its ``rbpose/@v1`` prefix, with a leading slash: ``/cam/cam0/frame``,
  ``/cam/cam0/info``, ``/cam/cam0/gt``, ``/track/demo/pose``, ``/track/demo/cmd``, ``/gpu/gpu0/status``. The prefix
  is in the file's ``rbpose`` metadata record (``key_prefix``, ``wire_version``).
- **schema name** = ``rbpose.<message kind>`` (``rbpose.frame``, ``rbpose.frame_info``, ``rbpose.ground_truth``,
  ``rbpose.pose_estimate``, ``rbpose.track_command``, ``rbpose.worker_status``); **schema encoding** =
  ``jsonschema`` (draft 2020-12; :func:`json_schema`): the protocol's own schema of the message map
  (``docs/schemas/<kind>.json``), in its JSON form for the JSON kinds.
- **message encoding**: frames are ``msgpack`` — the exact bytes that travelled on the bus (so a replay
  publishes bit-identical pixels, and any msgpack reader with the wire table of the README decodes them); the
  small messages are ``json`` (readable by Foxglove, jq, any JSON reader): the same map as on the wire, with
  each array ``{dtype, shape, data}`` carrying ``data`` as a flat list of numbers instead of raw bytes
  (:func:`wire_to_json`; exact: float64 and float32 values round-trip through JSON unchanged).
- log time = when the recorder received the message (ns, wall clock); publish time = the message's own
  ``publish_ns`` where it has one, else the log time.

:func:`decode_message` turns any recorded message back into its typed :mod:`rbpose.proto` message, through the
project's own validating decoder.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbpose.proto import Frame, FrameInfo, GroundTruth, PoseEstimate, ProtocolError, TrackCommand, WorkerStatus, keys
from rbpose.proto.codec import pack, unpack

from .sources import FrameSource, SourceFrame

__all__ = [
    "SCHEMA_PREFIX",
    "MESSAGE_TYPES",
    "RecordingError",
    "RecordedMessage",
    "McapRecording",
    "McapSource",
    "decode_message",
    "json_schema",
    "kind_of_key",
    "message_encoding",
    "topic_of_key",
    "wire_to_json",
    "json_to_wire",
]

SCHEMA_PREFIX = "rbpose."
#: message kind -> class, for every kind a recording may hold
MESSAGE_TYPES = {
    c.KIND: c for c in (Frame, FrameInfo, GroundTruth, PoseEstimate, TrackCommand, WorkerStatus)
}
#: the last key chunk of each recorded key -> message kind
_KIND_BY_SUFFIX = {"frame": "frame", "info": "frame_info", "gt": "ground_truth", "pose": "pose_estimate",
                   "cmd": "track_command", "status": "worker_status"}
_PREFIX_CHUNKS = keys.PREFIX.count("/") + 1


class RecordingError(ValueError):
    """A recording that cannot be read or replayed (the message names the file and the problem)."""


# --------------------------------------------------------------------------------------------- keys, topics


def kind_of_key(key: str) -> str:
    """The message kind carried on a bus key (``rbpose/@v1/track/t/pose`` -> ``pose_estimate``); ValueError
    for keys that are not recorded."""
    parts = str(key).split("/")
    if "/".join(parts[:_PREFIX_CHUNKS]) != keys.PREFIX or len(parts) != _PREFIX_CHUNKS + 3:
        raise ValueError(f"not a recordable rbpose key: {key!r}")
    group, ident, suffix = parts[_PREFIX_CHUNKS:]
    kind = _KIND_BY_SUFFIX.get(suffix)
    allowed = {"cam": {"frame", "info", "gt"}, "track": {"pose", "cmd"}, "gpu": {"status"}}
    if kind is None or suffix not in allowed.get(group, ()):
        raise ValueError(f"not a recordable rbpose key: {key!r}")
    keys.check_id(ident, group)
    return kind


def topic_of_key(key: str) -> str:
    """The MCAP topic of a bus key: the key without the ``rbpose/@v1`` prefix, with a leading slash."""
    kind_of_key(key)
    return "/" + "/".join(str(key).split("/")[_PREFIX_CHUNKS:])


def message_encoding(kind: str) -> str:
    """``msgpack`` for frames (the wire bytes), ``json`` for every other kind."""
    if kind not in MESSAGE_TYPES:
        raise ValueError(f"unknown message kind {kind!r}; recorded kinds: {', '.join(MESSAGE_TYPES)}")
    return "msgpack" if kind == Frame.KIND else "json"


# --------------------------------------------------------------------------------------------- json form


def _is_wire_array(v: Any) -> bool:
    return isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}


def wire_to_json(obj: Any) -> Any:
    """The JSON form of a decoded wire map: each array's raw ``data`` bytes become a flat list of numbers."""
    if _is_wire_array(obj) and isinstance(obj["data"], bytes | bytearray):
        return {"dtype": obj["dtype"], "shape": list(obj["shape"]),
                "data": np.frombuffer(obj["data"], np.dtype(obj["dtype"])).tolist()}
    if isinstance(obj, dict):
        return {k: wire_to_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [wire_to_json(v) for v in obj]
    if isinstance(obj, bytes | bytearray):
        raise ValueError("raw bytes outside an array have no JSON form (record that kind as msgpack)")
    return obj


def json_to_wire(obj: Any) -> Any:
    """Inverse of :func:`wire_to_json`: array ``data`` lists back to raw little-endian bytes of their dtype."""
    if _is_wire_array(obj) and isinstance(obj["data"], list):
        return {"dtype": obj["dtype"], "shape": list(obj["shape"]),
                "data": np.asarray(obj["data"], dtype=np.dtype(obj["dtype"])).tobytes()}
    if isinstance(obj, dict):
        return {k: json_to_wire(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [json_to_wire(v) for v in obj]
    return obj


def encode_for_recording(kind: str, wire: bytes) -> bytes:
    """The bytes written to the recording for one valid wire message of ``kind``: the wire bytes themselves
    (msgpack) or their JSON form. Raises :class:`~rbpose.proto.ProtocolError` for a message that does not decode."""
    cls = MESSAGE_TYPES[kind]
    cls.decode(wire)  # only valid messages are recorded
    if message_encoding(kind) == "msgpack":
        return bytes(wire)
    return json.dumps(wire_to_json(unpack(wire, kind, cls.MAX_BYTES)), allow_nan=False,
                      separators=(",", ":")).encode()


def decode_message(schema_name: str, encoding: str, data: bytes):
    """The typed message of one recorded message (schema ``rbpose.<kind>``, encoding ``msgpack`` | ``json``),
    validated by the project's decoder. Raises :class:`RecordingError` for a schema or encoding it does not know
    and :class:`~rbpose.proto.ProtocolError` for a message that does not validate."""
    kind = schema_name[len(SCHEMA_PREFIX):] if schema_name.startswith(SCHEMA_PREFIX) else None
    cls = MESSAGE_TYPES.get(kind)
    if cls is None:
        raise RecordingError(f"unknown schema {schema_name!r} (expected {SCHEMA_PREFIX}<kind>)")
    if encoding == "msgpack":
        return cls.decode(data)
    if encoding == "json":
        try:
            obj = json.loads(data)
        except ValueError as exc:
            raise ProtocolError(kind, "<payload>", f"not valid JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise ProtocolError(kind, "<payload>", "top level must be a JSON object")
        return cls.decode(pack(json_to_wire(obj)))
    raise RecordingError(f"unknown message encoding {encoding!r} for {schema_name} (expected msgpack or json)")


# --------------------------------------------------------------------------------------------- schemas


def _json_form(node: Any) -> Any:
    """A wire-map schema turned into the schema of its JSON form: every array's binary ``data`` becomes a list."""
    if isinstance(node, list):
        return [_json_form(v) for v in node]
    if not isinstance(node, dict):
        return node
    out = {k: _json_form(v) for k, v in node.items()}
    props = out.get("properties")
    if isinstance(props, dict) and {"dtype", "shape", "data"} <= set(props) and "contentEncoding" in props["data"]:
        dtypes = props["dtype"].get("enum", [])
        integer = bool(dtypes) and all(d[1] in "iu" for d in dtypes)
        props["data"] = {"type": "array", "items": {"type": "integer" if integer else "number"},
                         "description": "the values, row-major (on the wire: their little-endian bytes)"}
    return out


def json_schema(kind: str) -> dict:
    """The JSON Schema (draft 2020-12) of a recorded message of ``kind``: the protocol's own schema of the wire map
    (:func:`rbpose.proto.document.json_schema`, binary fields marked ``"contentEncoding": "binary"``) for frames,
    and for the JSON kinds that schema with each array's ``data`` as a list of numbers. Titled ``rbpose.<kind>``."""
    import copy

    from rbpose.proto.document import json_schema as wire_schema

    if kind not in MESSAGE_TYPES:
        raise ValueError(f"unknown message kind {kind!r}; recorded kinds: {', '.join(MESSAGE_TYPES)}")
    schema = copy.deepcopy(wire_schema(MESSAGE_TYPES[kind]))
    schema["title"] = SCHEMA_PREFIX + kind
    if message_encoding(kind) == "json":
        schema = _json_form(schema)
        schema["$id"] = f"{schema.get('$id', kind)}/json"
        schema["description"] = (schema.get("description", "") + " Recorded as JSON: each array's data is a flat "
                                 "list of numbers.").strip()
    return schema


# --------------------------------------------------------------------------------------------- reading


@dataclass
class RecordedMessage:
    """One message of a recording: its ``topic``, ``log_time_ns`` (when recorded) and the typed ``message``."""

    topic: str
    log_time_ns: int
    message: Any


class McapRecording:
    """An MCAP recording written by ``rbpose watch --record FILE.mcap``, opened for reading.

    ``topics`` maps each topic to its schema name; ``cameras`` lists the cameras with frames. Raises
    :class:`RecordingError` for a missing file, a file that is not MCAP, or one with no rbpose channels.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        from mcap.reader import make_reader

        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"recording {self.path} not found")
        self._file = open(self.path, "rb")
        try:
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
        except Exception as exc:  # mcap raises several types for a file that is not MCAP
            self._file.close()
            raise RecordingError(f"{self.path} is not a readable MCAP file ({type(exc).__name__}: {exc})") from None
        if summary is None:
            self._file.close()
            raise RecordingError(f"{self.path} has no MCAP summary (was the recording finished?)")
        self.topics = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()
                       if ch.schema_id in summary.schemas and summary.schemas[ch.schema_id].name.startswith(
                           SCHEMA_PREFIX)}
        if not self.topics:
            self._file.close()
            raise RecordingError(f"{self.path} holds no rbpose channels (schemas {SCHEMA_PREFIX}*)")
        self.message_counts = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                               for cid, ch in summary.channels.items()} if summary.statistics else {}
        self.cameras = sorted(t.split("/")[2] for t, s in self.topics.items() if s == SCHEMA_PREFIX + Frame.KIND)

    def messages(self, topics: list[str] | None = None) -> Iterator[RecordedMessage]:
        """The typed messages of ``topics`` (default: all rbpose topics), in log-time order."""
        wanted = list(self.topics) if topics is None else [t for t in topics if t in self.topics]
        if not wanted:
            return
        for schema, channel, msg in self._reader.iter_messages(topics=wanted, log_time_order=True):
            yield RecordedMessage(channel.topic, msg.log_time,
                                  decode_message(schema.name, channel.message_encoding, msg.data))

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> McapRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class RecordedFrame(SourceFrame):
    """A :class:`SourceFrame` read from a recording, with the ``frame_id`` it had on the bus."""

    frame_id: int = 0


class McapSource(FrameSource):
    """The frames of one camera of a recording, in recorded order, with their recorded ``stamp_ns``, frame
    ids, ``K``, depth (metres, when recorded) and ground truth (synthetic cameras). Pure producer: pacing
    (recorded timing, a fixed rate, or lockstep) is the caller's (``rbpose camera --source mcap``).

    ``camera``: which recorded camera; None picks the only one (RecordingError if the file has several or none).
    """

    def __init__(self, path: str | os.PathLike, camera: str | None = None) -> None:
        self.recording = McapRecording(path)
        cams = self.recording.cameras
        if camera is None:
            if len(cams) != 1:
                self.recording.close()
                raise RecordingError(f"{self.recording.path}: cameras {cams or 'none'} recorded; choose one")
            camera = cams[0]
        elif camera not in cams:
            self.recording.close()
            raise RecordingError(f"{self.recording.path}: no frames of camera {camera!r} (recorded: {cams or 'none'})")
        self.camera = camera
        self._frame_topic = f"/cam/{camera}/frame"
        self.frame_count = self.recording.message_counts.get(self._frame_topic)
        self._gt: dict[int, list[tuple[str, np.ndarray]]] = {}
        for m in self.recording.messages([f"/cam/{camera}/gt"]):
            g = m.message
            self._gt[g.frame_id] = [(o.object, _pose_matrix(o.quaternion_wxyz, o.translation_m)) for o in g.objects]

    def __iter__(self) -> Iterator[RecordedFrame]:
        for k, m in enumerate(self.recording.messages([self._frame_topic])):
            f = m.message
            yield RecordedFrame(f.rgb(), f.depth, f.K, f.stamp_ns, self._gt.get(f.frame_id, []), index=k,
                                frame_id=f.frame_id)

    def close(self) -> None:
        self.recording.close()


def _pose_matrix(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    from rbpose.common.geometry import pose_matrix, quaternion_to_matrix

    return pose_matrix(quaternion_to_matrix(q), t)
