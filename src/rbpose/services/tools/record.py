"""The MCAP writer of ``rbpose watch --record FILE.mcap``: every valid message it is given, one channel per key.

The file format (topics, schemas, encodings) is defined in :mod:`rbpose.scene.recording`, which also reads it
back. Frames are written as their wire bytes (message encoding ``msgpack``), the small messages as JSON;
each channel carries the JSON Schema of its kind. Chunks are zstd-compressed.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from pathlib import Path

from rbpose.proto import ProtocolError, keys
from rbpose.proto.codec import SCHEMA_VERSION, unpack
from rbpose.scene.recording import (
    MESSAGE_TYPES,
    SCHEMA_PREFIX,
    encode_for_recording,
    json_schema,
    kind_of_key,
    message_encoding,
    topic_of_key,
)

#: the bus keys a full recording subscribes to
RECORDED_KEYS = (keys.ALL_FRAMES, keys.ALL_FRAME_INFOS, keys.ALL_GROUND_TRUTH, keys.ALL_POSES,
                 keys.ALL_TRACK_COMMANDS, keys.ALL_WORKER_STATUS)


class McapRecorder:
    """Writes rbpose messages to an MCAP file. ``add(key, payload)`` records one wire message received on bus
    key ``key`` (refused with :class:`~rbpose.proto.ProtocolError` if it does not decode, ValueError if the key
    is not a recorded one); :meth:`close` writes the summary (a file not closed has no index).

    ``counts`` holds the messages written per kind.
    """

    def __init__(self, path: str | os.PathLike, chunk_size: int = 4 << 20) -> None:
        from mcap.writer import CompressionType, Writer

        from rbpose import __version__ as rbpose_version

        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise ValueError(f"an MCAP recording must end in .mcap, got {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"rbpose/{rbpose_version}")
        self._writer.add_metadata("rbpose", {"key_prefix": keys.PREFIX, "wire_version": str(SCHEMA_VERSION),
                                             "rbpose_version": str(rbpose_version)})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: Counter[str] = Counter()
        self._closed = False

    def _channel(self, key: str, kind: str) -> int:
        topic = topic_of_key(key)
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(kind)
            if sid is None:
                sid = self._writer.register_schema(SCHEMA_PREFIX + kind, "jsonschema",
                                                   json.dumps(json_schema(kind), indent=1).encode())
                self._schemas[kind] = sid
            cid = self._writer.register_channel(topic, message_encoding(kind), sid)
            self._channels[topic] = cid
        return cid

    def add(self, key: str, payload: bytes, log_time_ns: int | None = None) -> str:
        """Record one message; returns its kind. ``log_time_ns`` defaults to now (wall clock)."""
        if self._closed:
            raise RuntimeError(f"recording {self.path} is closed")
        kind = kind_of_key(key)
        data = encode_for_recording(kind, payload)
        log_time = time.time_ns() if log_time_ns is None else int(log_time_ns)
        publish = log_time
        try:
            obj = unpack(payload, kind, MESSAGE_TYPES[kind].MAX_BYTES)
            publish = int(obj.get("publish_ns") or obj.get("stamp_ns") or log_time)
        except ProtocolError:  # already validated by encode_for_recording; kept for safety
            pass
        self._writer.add_message(self._channel(key, kind), log_time, data, publish, self.counts[kind])
        self.counts[kind] += 1
        return kind

    def close(self) -> None:
        """Finish the file (summary, indexes, statistics); idempotent."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
