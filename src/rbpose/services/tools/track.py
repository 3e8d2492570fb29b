"""``rbpose track start|stop|reset|list``: control tracks from the command line."""

from __future__ import annotations

import argparse
import json

import numpy as np

from rbpose.common.bus import session
from rbpose.common.config import add_bus_arguments, bus_config_from_args


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(np.isfinite(vals)):
        raise ValueError(f"{what} must be {n} finite comma-separated numbers, got {text!r}")
    return vals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("action", choices=("start", "stop", "reset", "list"))
    parser.add_argument("--track", help="track id (default: <object>-<camera>)")
    parser.add_argument("--camera", default="cam0")
    parser.add_argument("--object", help="object name (a shipped model)")
    parser.add_argument("--bbox", help="initial 2D box x,y,w,h in pixels")
    parser.add_argument("--pose", help="initial pose qw,qx,qy,qz,tx,ty,tz (quaternion wxyz, metres)")
    parser.add_argument("--wait", type=float, default=5.0, help="seconds to wait for a filter and a GPU worker")


def run(args: argparse.Namespace) -> int:
    from rbpose.client import TrackerClient

    with session(bus_config_from_args(args, role="client")) as s, TrackerClient(session=s) as client:
        if args.action == "list":
            import time

            time.sleep(min(args.wait, 1.0))
            print(json.dumps({"gpu_workers": client.workers(), "filters": client.filters(),
                              "tracks": client.tracks()}, indent=2))
            return 0
        if args.action != "stop" and not args.object:
            raise ValueError(f"track {args.action} needs --object")
        track = args.track or f"{args.object}-{args.camera}"
        if args.action == "stop":
            client.stop(track)
            print(f"stopped {track}")
            return 0
        client.wait_ready(args.wait)
        bbox = tuple(_floats(args.bbox, 4, "--bbox")) if args.bbox else None
        pose = None
        if args.pose:
            v = _floats(args.pose, 7, "--pose")
            q = np.array(v[:4])
            pose = (q / np.linalg.norm(q), np.array(v[4:]))
        getattr(client, args.action)(track, args.object, args.camera, bbox=bbox, pose=pose)
        print(f"{args.action} {track}: {args.object} on {args.camera}")
        import time

        time.sleep(0.3)  # let the command leave before the session closes
    return 0
