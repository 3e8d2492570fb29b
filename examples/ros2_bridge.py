"""Forward rbpose poses to ROS 2 through zenoh-bridge-ros2dds (see docs/ros2.md for the recipe).

    python examples/ros2_bridge.py                       # every track; CDR payloads (needs pycdr2)
    python examples/ros2_bridge.py --track t1 --encoding json --echo

Each :class:`~rbpose.proto.PoseEstimate` becomes two ROS 2 messages, built as plain dicts with the ROS field
names (``rosidl_runtime_py.set_message_fields`` accepts them as they are):

- ``geometry_msgs/msg/PoseWithCovarianceStamped`` on the Zenoh key ``<prefix>/<track>/pose``;
- ``vision_msgs/msg/Detection3DArray`` (one detection per estimate) on ``<prefix>/<camera>/detections``.

zenoh-bridge-ros2dds maps the ROS topic ``/rbpose/t1/pose`` to the Zenoh key ``rbpose/t1/pose`` (the name
without its leading slash, behind the bridge's namespace if it has one) and hands the payload to DDS as it is,
so the payload must be the message's CDR serialisation: ``--encoding cdr`` (the default) does it with the pure
Python ``pycdr2`` package (``pip install pycdr2==1.0.0``); ``--encoding json`` publishes the dicts as JSON
for non-ROS consumers.

Conventions (docs/ros2.md has the table): frame ``<camera>_optical_frame`` (the OpenCV camera frame is the
ROS optical frame: x right, y down, z forward); ROS quaternions are (x, y, z, w), ours (w, x, y, z); the
covariance is the same 6x6 row-major matrix over (x, y, z, rotation about the fixed X, Y, Z axes of the
header frame), m² and rad²; ``header.stamp`` is the frame's capture stamp.
"""

# No ``from __future__ import annotations`` here: pycdr2 reads the field annotations of the CDR structs below
# at runtime and cannot resolve them from strings.
import argparse
import json
import re
import sys
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, TextIO

import numpy as np

from rbpose.client import PoseEstimate, TrackerClient
from rbpose.common.config import BusConfig, add_bus_arguments, bus_config_from_args

try:  # optional: the CDR serialisation ROS 2 (and zenoh-bridge-ros2dds) expect
    from pycdr2 import IdlStruct
    from pycdr2.types import array, float64, int32, sequence, uint32

    HAVE_CDR = True
except ImportError:  # pragma: no cover - depends on the environment
    HAVE_CDR = False

DEFAULT_STATUSES = ("ok", "stale")
ENCODINGS = ("cdr", "json")
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
DETECTIONS_TYPE = "vision_msgs/msg/Detection3DArray"


# -- names and frames -----------------------------------------------------------------------------------------
def ros_name(ident: str) -> str:
    """A valid ROS 2 name token for an rbpose id: other characters than ``[A-Za-z0-9_]`` become ``_``,
    repeated underscores are merged, and a leading digit gets an ``n`` in front (``cam-0.a`` -> ``cam_0_a``,
    ``006_mustard`` -> ``n006_mustard``)."""
    token = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", ident))
    if not token:
        return "unnamed"
    return f"n{token}" if token[0].isdigit() else token


def optical_frame(camera: str) -> str:
    """The ROS frame id of an rbpose camera: ``<camera>_optical_frame`` (OpenCV axes = ROS optical frame)."""
    return f"{ros_name(camera)}_optical_frame"


def pose_key(prefix: str, track: str) -> str:
    """Zenoh key of a track's ``PoseWithCovarianceStamped`` (ROS topic ``/<prefix>/<track>/pose``)."""
    return f"{prefix}/{ros_name(track)}/pose"


def detections_key(prefix: str, camera: str) -> str:
    """Zenoh key of a camera's ``Detection3DArray`` (ROS topic ``/<prefix>/<camera>/detections``)."""
    return f"{prefix}/{ros_name(camera)}/detections"


# -- messages as dicts ----------------------------------------------------------------------------------------
def ros_time(stamp_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` of integer nanoseconds: ``{"sec", "nanosec"}``."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(est: PoseEstimate) -> dict[str, Any]:
    """``std_msgs/Header``: the capture stamp of the estimate's frame, in the camera's optical frame."""
    return {"stamp": ros_time(est.stamp_ns), "frame_id": optical_frame(est.camera)}


def ros_pose(quaternion_wxyz: np.ndarray, translation_m: np.ndarray) -> dict[str, Any]:
    """``geometry_msgs/Pose`` from our (w, x, y, z) quaternion and translation in metres."""
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    px, py, pz = (float(v) for v in translation_m)
    return {"position": {"x": px, "y": py, "z": pz}, "orientation": {"x": x, "y": y, "z": z, "w": w}}


def pose_with_covariance(est: PoseEstimate) -> dict[str, Any]:
    """``geometry_msgs/PoseWithCovariance``: the pose ``T_cam_obj`` and the 36 covariance entries, row-major
    over (x, y, z, rx, ry, rz) — the same order and units as ours, so they are copied unchanged."""
    return {
        "pose": ros_pose(est.quaternion_wxyz, est.translation_m),
        "covariance": [float(v) for v in np.asarray(est.covariance, np.float64).reshape(36)],
    }


def pose_with_covariance_stamped(est: PoseEstimate) -> dict[str, Any]:
    """``geometry_msgs/PoseWithCovarianceStamped`` of one estimate."""
    return {"header": header(est), "pose": pose_with_covariance(est)}


@lru_cache(maxsize=256)
def object_box(name: str) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """``(centre_m, extents_m)`` of an object's bounding box in its mesh frame, from the object registry, or
    None for an object the registry does not know (then the detection's box has size 0 at the object origin)."""
    try:
        from rbpose.scene.objects import get_object

        info = get_object(name)
        return tuple(float(v) for v in info.center_m), tuple(float(v) for v in info.extents_m)
    except Exception:  # unknown object, or no assets on this machine
        return None


def detection3d_array(est: PoseEstimate) -> dict[str, Any]:
    """``vision_msgs/Detection3DArray`` holding one ``Detection3D`` for the estimate.

    ``results[0].hypothesis.class_id`` is the object name, ``score`` the confidence clipped to [0, 1],
    ``results[0].pose`` the object pose with covariance; ``bbox.center`` is the centre of the object's
    bounding box (rotated with the object), ``bbox.size`` its extents in metres; ``id`` is the track id.
    """
    box = object_box(est.object)
    R = est.matrix()[:3, :3]
    if box is None:
        centre, size = np.asarray(est.translation_m, np.float64), (0.0, 0.0, 0.0)
    else:
        centre, size = R @ np.asarray(box[0]) + est.translation_m, box[1]
    h = header(est)
    detection = {
        "header": h,
        "results": [
            {
                "hypothesis": {"class_id": est.object, "score": float(np.clip(est.confidence, 0.0, 1.0))},
                "pose": pose_with_covariance(est),
            }
        ],
        "bbox": {
            "center": ros_pose(est.quaternion_wxyz, centre),
            "size": {"x": float(size[0]), "y": float(size[1]), "z": float(size[2])},
        },
        "id": est.track,
    }
    return {"header": h, "detections": [detection]}


# -- CDR (optional) -------------------------------------------------------------------------------------------
if HAVE_CDR:

    @dataclass
    class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
        sec: int32
        nanosec: uint32

    @dataclass
    class Header(IdlStruct, typename="std_msgs/msg/Header"):
        stamp: Time
        frame_id: str

    @dataclass
    class Point(IdlStruct, typename="geometry_msgs/msg/Point"):
        x: float64
        y: float64
        z: float64

    @dataclass
    class Quaternion(IdlStruct, typename="geometry_msgs/msg/Quaternion"):
        x: float64
        y: float64
        z: float64
        w: float64

    @dataclass
    class Vector3(IdlStruct, typename="geometry_msgs/msg/Vector3"):
        x: float64
        y: float64
        z: float64

    @dataclass
    class Pose(IdlStruct, typename="geometry_msgs/msg/Pose"):
        position: Point
        orientation: Quaternion

    @dataclass
    class PoseWithCovariance(IdlStruct, typename="geometry_msgs/msg/PoseWithCovariance"):
        pose: Pose
        covariance: array[float64, 36]

    @dataclass
    class PoseWithCovarianceStamped(IdlStruct, typename="geometry_msgs/msg/PoseWithCovarianceStamped"):
        header: Header
        pose: PoseWithCovariance

    @dataclass
    class ObjectHypothesis(IdlStruct, typename="vision_msgs/msg/ObjectHypothesis"):
        class_id: str
        score: float64

    @dataclass
    class ObjectHypothesisWithPose(IdlStruct, typename="vision_msgs/msg/ObjectHypothesisWithPose"):
        hypothesis: ObjectHypothesis
        pose: PoseWithCovariance

    @dataclass
    class BoundingBox3D(IdlStruct, typename="vision_msgs/msg/BoundingBox3D"):
        center: Pose
        size: Vector3

    @dataclass
    class Detection3D(IdlStruct, typename="vision_msgs/msg/Detection3D"):
        header: Header
        results: sequence[ObjectHypothesisWithPose]
        bbox: BoundingBox3D
        id: str

    @dataclass
    class Detection3DArray(IdlStruct, typename="vision_msgs/msg/Detection3DArray"):
        header: Header
        detections: sequence[Detection3D]

    def _header(d: dict) -> Header:
        return Header(Time(int(d["stamp"]["sec"]), int(d["stamp"]["nanosec"])), str(d["frame_id"]))

    def _pose(d: dict) -> Pose:
        return Pose(Point(**d["position"]), Quaternion(**d["orientation"]))

    def _pwc(d: dict) -> PoseWithCovariance:
        return PoseWithCovariance(_pose(d["pose"]), [float(v) for v in d["covariance"]])

    def _detection(d: dict) -> Detection3D:
        results = [
            ObjectHypothesisWithPose(ObjectHypothesis(r["hypothesis"]["class_id"], r["hypothesis"]["score"]),
                                     _pwc(r["pose"]))
            for r in d["results"]
        ]
        bbox = BoundingBox3D(_pose(d["bbox"]["center"]), Vector3(**d["bbox"]["size"]))
        return Detection3D(_header(d["header"]), results, bbox, str(d["id"]))


def to_cdr(ros_type: str, msg: dict[str, Any]) -> bytes:
    """CDR serialisation (little-endian, with the 4-byte encapsulation header ROS 2 uses) of a message dict
    of ``ros_type`` (:data:`POSE_TYPE` or :data:`DETECTIONS_TYPE`). Needs ``pycdr2``."""
    if not HAVE_CDR:
        raise ModuleNotFoundError("CDR encoding needs pycdr2 (pip install pycdr2==1.0.0); or use --encoding json")
    if ros_type == POSE_TYPE:
        return PoseWithCovarianceStamped(_header(msg["header"]), _pwc(msg["pose"])).serialize()
    if ros_type == DETECTIONS_TYPE:
        return Detection3DArray(_header(msg["header"]), [_detection(d) for d in msg["detections"]]).serialize()
    raise ValueError(f"unknown ROS type {ros_type!r}; known: {POSE_TYPE}, {DETECTIONS_TYPE}")


def encode(ros_type: str, msg: dict[str, Any], encoding: str) -> bytes:
    """The payload of ``msg`` in ``encoding`` ("cdr" for ROS 2, "json" for anything else)."""
    if encoding == "cdr":
        return to_cdr(ros_type, msg)
    if encoding == "json":
        return json.dumps(msg).encode()
    raise ValueError(f"unknown encoding {encoding!r}; use one of {', '.join(ENCODINGS)}")


# -- the bridge -----------------------------------------------------------------------------------------------
def main(
    conf: BusConfig,
    prefix: str = "rbpose",
    track: str | None = None,
    object: str | None = None,
    camera: str | None = None,
    encoding: str = "cdr",
    statuses: tuple[str, ...] = DEFAULT_STATUSES,
    count: int | None = None,
    duration: float | None = None,
    echo: TextIO | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> int:
    """Forward estimates (filtered by ``track`` / ``object`` / ``camera``, and by ``statuses``) as ROS 2
    messages on ``<prefix>/...`` keys; returns how many estimates were forwarded.

    ``encoding``: "cdr" (ROS 2, needs pycdr2) or "json". ``echo``: also write each message dict as a JSON line
    ``{"key", "type", "msg"}``. Stops after ``count`` estimates, ``duration`` s, or when ``stop`` is set;
    ``ready`` is set once the pose subscription is declared."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; use one of {', '.join(ENCODINGS)}")
    if encoding == "cdr" and not HAVE_CDR:
        raise ModuleNotFoundError("CDR encoding needs pycdr2 (pip install pycdr2==1.0.0); or use --encoding json")
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*", prefix):
        raise ValueError(f"prefix {prefix!r} is not a ROS 2 name without its leading slash (e.g. robot1/rbpose)")
    stop = stop or threading.Event()
    end = None if duration is None else time.monotonic() + duration
    forwarded = 0
    with TrackerClient(conf) as client, client.poses(track=track, object=object, camera=camera) as poses:
        publishers: dict[str, Any] = {}

        def put(key: str, ros_type: str, msg: dict[str, Any]) -> None:
            if key not in publishers:
                publishers[key] = client.session.declare_publisher(key)
            publishers[key].put(encode(ros_type, msg, encoding))
            if echo is not None:
                echo.write(json.dumps({"key": key, "type": ros_type, "msg": msg}) + "\n")
                echo.flush()

        if ready is not None:
            ready.set()
        try:
            while not stop.is_set() and (count is None or forwarded < count):
                if end is not None and time.monotonic() >= end:
                    break
                est = poses.get(timeout=0.1)
                if est is None or est.status not in statuses:
                    continue
                put(pose_key(prefix, est.track), POSE_TYPE, pose_with_covariance_stamped(est))
                put(detections_key(prefix, est.camera), DETECTIONS_TYPE, detection3d_array(est))
                forwarded += 1
        finally:
            for pub in publishers.values():
                pub.undeclare()
    return forwarded


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Forward rbpose poses to ROS 2 via zenoh-bridge-ros2dds.")
    add_bus_arguments(parser)
    parser.add_argument("--prefix", default="rbpose", help="first part of the keys / ROS topics (default rbpose)")
    parser.add_argument("--track", help="only this track")
    parser.add_argument("--object", help="only this object")
    parser.add_argument("--camera", help="only this camera")
    parser.add_argument("--encoding", choices=ENCODINGS, default="cdr", help="payload encoding (default cdr)")
    parser.add_argument("--statuses", default=",".join(DEFAULT_STATUSES),
                        help="track statuses to forward, comma-separated (default ok,stale)")
    parser.add_argument("--count", type=int, help="stop after N estimates")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--echo", action="store_true", help="print each message as a JSON line")
    args = parser.parse_args()
    try:
        n = main(bus_config_from_args(args), args.prefix, args.track, args.object, args.camera, args.encoding,
                 tuple(s.strip() for s in args.statuses.split(",") if s.strip()), args.count, args.duration,
                 sys.stdout if args.echo else None)
    except KeyboardInterrupt:
        sys.exit(130)
    print(f"forwarded {n} estimates", file=sys.stderr)
