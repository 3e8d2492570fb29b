"""Print pose estimates as JSON lines (``rbpose.client.TrackerClient.poses``).

    python examples/print_poses.py                        # every track, until Ctrl-C
    python examples/print_poses.py --track t1 --count 10  # ten estimates of track t1, then exit
    python examples/print_poses.py --object 006_mustard_bottle --camera cam0 --duration 5

One JSON object per line: ``track``, ``object``, ``camera``, ``frame_id``, ``stamp_ns`` (the frame's capture
stamp), ``status`` ("initialising" | "ok" | "stale" | "lost"), ``confidence`` (best cosine similarity),
``quaternion_wxyz`` and ``translation_m`` (the pose ``T_cam_obj`` of the object in the OpenCV camera frame,
metres), ``covariance`` (6x6 over x, y, z, rx, ry, rz in m² / rad², row-major) and ``latency_ms``. Malformed
messages on the bus are skipped (their number is printed on stderr at the end).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any, TextIO

from rbpose.client import PoseEstimate, TrackerClient
from rbpose.common.config import BusConfig, add_bus_arguments, bus_config_from_args


def pose_record(est: PoseEstimate) -> dict[str, Any]:
    """A JSON-able dict of one estimate (see the module docstring for the fields and units)."""
    return {
        "track": est.track,
        "object": est.object,
        "camera": est.camera,
        "frame_id": est.frame_id,
        "stamp_ns": est.stamp_ns,
        "status": est.status,
        "confidence": round(float(est.confidence), 5),
        "quaternion_wxyz": [round(float(v), 7) for v in est.quaternion_wxyz],
        "translation_m": [round(float(v), 6) for v in est.translation_m],
        "covariance": [[float(v) for v in row] for row in est.covariance],
        "latency_ms": {k: round(float(v), 3) for k, v in est.latency_ms.items()},
    }


def main(
    conf: BusConfig,
    track: str | None = None,
    object: str | None = None,
    camera: str | None = None,
    count: int | None = None,
    duration: float | None = None,
    out: TextIO | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> int:
    """Print estimates (filtered by ``track`` / ``object`` / ``camera``) as JSON lines on ``out`` (stdout);
    returns how many were printed.

    Stops after ``count`` estimates, ``duration`` seconds, or when ``stop`` is set. ``ready`` (optional) is set
    once the subscription is declared, so a caller can start publishing without losing the first poses."""
    out = out or sys.stdout
    stop = stop or threading.Event()
    end = None if duration is None else time.monotonic() + duration
    printed = 0
    with TrackerClient(conf) as client, client.poses(track=track, object=object, camera=camera) as poses:
        print("print_poses: listening", file=sys.stderr, flush=True)
        if ready is not None:
            ready.set()
        while not stop.is_set() and (count is None or printed < count):
            if end is not None and time.monotonic() >= end:
                break
            est = poses.get(timeout=0.1)
            if est is None:
                continue
            out.write(json.dumps(pose_record(est)) + "\n")
            out.flush()
            printed += 1
        if poses.malformed:
            print(f"skipped {poses.malformed} malformed pose messages", file=sys.stderr)
    return printed


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Print rbpose pose estimates as JSON lines.")
    add_bus_arguments(parser)
    parser.add_argument("--track", help="only this track")
    parser.add_argument("--object", help="only this object")
    parser.add_argument("--camera", help="only this camera")
    parser.add_argument("--count", type=int, help="stop after N estimates")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    args = parser.parse_args()
    try:
        main(bus_config_from_args(args), args.track, args.object, args.camera, args.count, args.duration)
    except KeyboardInterrupt:
        sys.exit(130)
