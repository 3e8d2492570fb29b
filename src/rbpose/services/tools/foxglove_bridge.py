"""``rbpose view --foxglove``: a live Foxglove view of a running deployment (the ``foxglove-sdk`` WebSocket server).

Open it in Foxglove (app or desktop): *Open connection → Foxglove WebSocket → ws://HOST:PORT*, and load the layout
``examples/foxglove_layout.json`` (made for ``rbpose demo``: camera ``cam0``, track ``demo``). Channels:

====================================  ==========================  ============================================
topic                                 schema                      what
====================================  ==========================  ============================================
``/cam/<camera>/image``               ``foxglove.CompressedImage``  each frame as JPEG (a JPEG frame is passed on
                                                                  as it came, an rgb8 one is compressed)
``/cam/<camera>/calibration``         ``foxglove.CameraCalibration``  K of each frame (no distortion), its size
``/tf``                               ``foxglove.FrameTransform``  each pose: parent = the camera's frame (its
                                                                  id; OpenCV optical axes), child = the track id
``/cam/<camera>/objects``             ``foxglove.SceneUpdate``    per track an entity in the track's frame
                                                                  (frame-locked): the object's mesh (decimated
                                                                  to ``max_faces`` triangles), coloured by status
``/track/<track>/stats``              ``rbpose.TrackStats`` (JSON)  status (and ``status_code`` for plots),
                                                                  confidence, latency breakdown (ms), translation
====================================  ==========================  ============================================

Every message is stamped with its frame's capture time. Status colours (RGBA 0..1): ok green, initialising yellow,
stale orange, lost red (:data:`rbpose.services.tools.view.STATUS_COLOURS`). Frames are taken latest-wins per
camera (a slow viewer skips frames, never builds a backlog); poses first-in first-out.

:class:`FoxgloveBridge` is the part that turns rbpose messages into Foxglove channels (no bus);
:func:`run` is the loop around it. :func:`decimate_mesh` is pure numpy.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from typing import Any

import numpy as np

from rbpose.common.bus import BadInputLog, FifoSubscriber, LatestByKey, StopFlag, session
from rbpose.common.config import bus_config_from_args
from rbpose.proto import Frame, PoseEstimate, ProtocolError, keys

from .view import STATUS_COLOURS, MeshCache, ViewInputError

log = logging.getLogger("rbpose.view.foxglove")

#: numeric status for plots (Foxglove plots numbers): higher is healthier
STATUS_CODES = {"lost": 0, "stale": 1, "initialising": 2, "ok": 3}
TRACK_STATS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "rbpose.TrackStats",
    "description": "one pose of a track: its status, confidence and latency",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
                      "description": "capture time of the frame"},
        "track": {"type": "string"}, "object": {"type": "string"}, "camera": {"type": "string"},
        "frame_id": {"type": "integer"},
        "status": {"enum": list(STATUS_CODES)},
        "status_code": {"type": "integer", "description": "lost 0, stale 1, initialising 2, ok 3"},
        "confidence": {"type": "number", "description": "best cosine similarity, -1..1"},
        "latency_ms": {"type": "object", "additionalProperties": {"type": "number"},
                       "description": "total (frame published -> pose published), frame_in, score_roundtrip, "
                                      "worker_queue/crop/encode/compare, filter; ms"},
        "translation_m": {"type": "array", "items": {"type": "number"}, "description": "camera frame, metres"},
    },
    "required": ["timestamp", "track", "camera", "frame_id", "status", "status_code", "confidence", "latency_ms"],
}


def decimate_mesh(vertices: np.ndarray, faces: np.ndarray, max_faces: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """A coarser copy of a triangle mesh by vertex clustering: vertices ``(V, 3)`` (m) are snapped to a grid,
    those in one cell merged (their mean), and triangles that collapse dropped; the cell grows ×1.25 until at
    most ``max_faces`` triangles remain. Returns ``(vertices (V', 3) float64, faces (F', 3) int64)``; a mesh
    already small enough is returned as it is (unused vertices dropped)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"need vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if max_faces < 1:
        raise ValueError(f"max_faces must be >= 1, got {max_faces}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("faces index vertices that do not exist")

    def compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        used, inv = np.unique(f.ravel(), return_inverse=True)
        return v[used], inv.reshape(-1, 3)

    if len(f) <= max_faces:
        return compact(v, f)
    extent = float(np.ptp(v, axis=0).max()) or 1.0
    cell = extent / 64.0
    while True:
        key = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
        _, cluster = np.unique(key, axis=0, return_inverse=True)
        cluster = cluster.ravel()
        n = int(cluster.max()) + 1
        centres = np.zeros((n, 3))
        np.add.at(centres, cluster, v)
        centres /= np.bincount(cluster, minlength=n)[:, None]
        g = cluster[f]
        g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])]  # collapsed triangles out
        first = np.unique(np.sort(g, axis=1), axis=0, return_index=True)[1]
        g = g[np.sort(first)]  # each triangle once, its winding kept
        if len(g) <= max_faces or cell > extent:
            return compact(centres, g)
        cell *= 1.25


def _colour(status: str, alpha: float = 0.6):
    from foxglove.messages import Color

    r, g, b = STATUS_COLOURS.get(status, (255, 255, 255))
    return Color(r=r / 255.0, g=g / 255.0, b=b / 255.0, a=alpha)


def _stamp(ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


class FoxgloveBridge:
    """A Foxglove WebSocket server on ``host``:``port`` (0 = any free port; :attr:`port` is the one used) fed with
    rbpose frames (:meth:`on_frame`) and poses (:meth:`on_pose`). ``jpeg_quality`` (1..100) for rgb8 frames,
    ``max_faces`` per object mesh, ``meshes`` where meshes come from. Channels are created on first use (one set
    per camera, one stats channel per track), in a context of their own. Use as a context manager."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, jpeg_quality: int = 80,
                 max_faces: int = 2000, meshes: MeshCache | None = None) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel

        if not 0 <= int(port) <= 65535:
            raise ViewInputError(f"--port must be in 0..65535, got {port}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ViewInputError(f"JPEG quality must be in 1..100, got {jpeg_quality}")
        self.jpeg_quality = int(jpeg_quality)
        self.max_faces = int(max_faces)
        self.meshes = meshes or MeshCache()
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="rbpose", host=host, port=int(port), context=self.context)
        except Exception as exc:  # the SDK raises its own error type for a port in use
            raise ViewInputError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None
        self.host = host
        self.port = int(self.server.port)
        self._tf = FrameTransformChannel("/tf", context=self.context)
        self._cameras: dict[str, tuple[Any, Any, Any]] = {}
        self._stats: dict[str, Any] = {}
        self._primitives: dict[tuple[str, str], Any] = {}  # (object, status) -> TriangleListPrimitive
        self.counts = {"frames": 0, "poses": 0}

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _camera(self, camera: str) -> tuple[Any, Any, Any]:
        if camera not in self._cameras:
            from foxglove.channels import CameraCalibrationChannel, CompressedImageChannel, SceneUpdateChannel

            self._cameras[camera] = (CompressedImageChannel(f"/cam/{camera}/image", context=self.context),
                                     CameraCalibrationChannel(f"/cam/{camera}/calibration", context=self.context),
                                     SceneUpdateChannel(f"/cam/{camera}/objects", context=self.context))
        return self._cameras[camera]

    def _stats_channel(self, track: str):
        if track not in self._stats:
            import foxglove

            schema = foxglove.Schema(name="rbpose.TrackStats", encoding="jsonschema",
                                     data=json.dumps(TRACK_STATS_SCHEMA).encode())
            self._stats[track] = foxglove.Channel(f"/track/{track}/stats", schema=schema, message_encoding="json",
                                                  context=self.context)
        return self._stats[track]

    def on_frame(self, frame: Frame) -> None:
        """Send one frame: its JPEG image and its calibration, on its camera's channels."""
        import cv2
        from foxglove.messages import CameraCalibration, CompressedImage

        image, calibration, _ = self._camera(frame.camera)
        if frame.encoding == "jpeg":
            data = bytes(frame.data)
        else:
            ok, buf = cv2.imencode(".jpg", frame.rgb()[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise ValueError(f"frame {frame.frame_id} of {frame.camera}: JPEG encoding failed")
            data = buf.tobytes()
        ts = _stamp(frame.stamp_ns)
        K = np.asarray(frame.K, np.float64)
        P = np.hstack([K, np.zeros((3, 1))])
        image.log(CompressedImage(timestamp=ts, frame_id=frame.camera, data=data, format="jpeg"),
                  log_time=frame.stamp_ns)
        calibration.log(CameraCalibration(timestamp=ts, frame_id=frame.camera, width=frame.width, height=frame.height,
                                          distortion_model="", D=[], K=K.ravel().tolist(),
                                          R=np.eye(3).ravel().tolist(), P=P.ravel().tolist()),
                        log_time=frame.stamp_ns)
        self.counts["frames"] += 1

    def _primitive(self, object_name: str, status: str):
        key = (object_name, status)
        if key not in self._primitives:
            from foxglove.messages import Point3, TriangleListPrimitive

            mesh = self.meshes.get(object_name)
            if mesh is None:
                self._primitives[key] = None
            else:
                v, f = decimate_mesh(mesh[0], mesh[1], self.max_faces)
                self._primitives[key] = TriangleListPrimitive(
                    points=[Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in v],
                    indices=[int(i) for i in f.ravel()], color=_colour(status))
        return self._primitives[key]

    def on_pose(self, pose: PoseEstimate) -> None:
        """Send one pose: its transform (camera -> track), its mesh entity and its stats."""
        from foxglove.messages import FrameTransform, Quaternion, SceneEntity, SceneUpdate, Vector3

        _, _, objects = self._camera(pose.camera)
        ts = _stamp(pose.stamp_ns)
        w, x, y, z = (float(v) for v in pose.quaternion_wxyz)
        t = [float(v) for v in pose.translation_m]
        self._tf.log(FrameTransform(timestamp=ts, parent_frame_id=pose.camera, child_frame_id=pose.track,
                                    translation=Vector3(x=t[0], y=t[1], z=t[2]),
                                    rotation=Quaternion(x=x, y=y, z=z, w=w)), log_time=pose.stamp_ns)
        prim = self._primitive(pose.object, pose.status)
        objects.log(SceneUpdate(entities=[SceneEntity(
            timestamp=ts, frame_id=pose.track, id=pose.track, frame_locked=True,
            triangles=[prim] if prim is not None else [])]), log_time=pose.stamp_ns)
        self._stats_channel(pose.track).log({
            "timestamp": {"sec": int(pose.stamp_ns) // 1_000_000_000, "nsec": int(pose.stamp_ns) % 1_000_000_000},
            "track": pose.track, "object": pose.object, "camera": pose.camera, "frame_id": int(pose.frame_id),
            "status": pose.status, "status_code": STATUS_CODES.get(pose.status, -1),
            "confidence": float(pose.confidence), "latency_ms": {k: float(v) for k, v in pose.latency_ms.items()},
            "translation_m": t,
        }, log_time=pose.stamp_ns)
        self.counts["poses"] += 1

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> FoxgloveBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run(args: argparse.Namespace) -> int:
    """The ``rbpose view --foxglove`` loop: frames (latest per camera) and poses from the bus into the bridge."""
    if args.camera:
        keys.check_id(args.camera, "camera")
    if args.track:
        keys.check_id(args.track, "track")
    if args.duration is not None and not args.duration > 0:
        raise ViewInputError(f"--duration must be > 0, got {args.duration}")
    stop = StopFlag()
    bad = BadInputLog(log)
    start = time.monotonic()
    end = start + args.duration if args.duration else None
    bridge = FoxgloveBridge(args.host, args.port, jpeg_quality=args.jpeg_quality,
                            max_faces=args.max_faces, meshes=MeshCache(args.max_texture_px))
    try:
        with session(bus_config_from_args(args, role="monitor")) as s:
            import threading

            wake = threading.Event()
            frames = LatestByKey(s, keys.frame(args.camera) if args.camera else keys.ALL_FRAMES, wake=wake)
            poses = FifoSubscriber(s, keys.pose(args.track) if args.track else keys.ALL_POSES, maxsize=10_000,
                                   wake=wake)
            token = s.liveliness().declare_token(keys.alive("consumer", f"view-foxglove-{os.getpid()}"))
            print(f"rbpose view: Foxglove bridge on {bridge.url} (in Foxglove: Open connection -> Foxglove "
                  "WebSocket; layout examples/foxglove_layout.json)", file=sys.stderr, flush=True)
            while not stop.is_set() and (end is None or time.monotonic() < end):
                wake.wait(0.05)
                wake.clear()
                while (item := poses.get(timeout=0)) is not None:
                    p = bad.decode(PoseEstimate, item[1])
                    if p is not None and (not args.camera or p.camera == args.camera):
                        bridge.on_pose(p)
                for _, payload in frames.take(timeout=0).items():
                    try:
                        bridge.on_frame(Frame.decode(payload))
                    except ProtocolError as exc:
                        bad.refuse(Frame.KIND, str(exc))
            token.undeclare()
            dropped = frames.dropped
            frames.close()
            poses.close()
    finally:
        bridge.close()
    print(json.dumps({"foxglove": bridge.url, "frames_sent": bridge.counts["frames"],
                      "poses_sent": bridge.counts["poses"], "frames_skipped": dropped,
                      "cameras": sorted(bridge._cameras), "tracks": sorted(bridge._stats),
                      "bad_messages": bad.total, "seconds": round(time.monotonic() - start, 2)}), flush=True)
    return 0
