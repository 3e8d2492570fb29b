"""Pose consumer of ``test_two_hosts.py``, run inside host A's network namespace (``ip netns exec``).

Joins the bus with ``--config`` (the consumer certificate where the file has a ``security`` section) and prints
``{"ready": true}``, then one JSON line per pose: ``{"t": <CLOCK_MONOTONIC s>, "wall_ns", "track", "status", "frame_id",
"publish_ns"}`` (the monotonic clock is the machine's, so the test can compare it with when it cut the link;
``publish_ns`` is when the filter published the pose, on the same machine's wall clock; ``why``: what a failing
test prints of the pose: confidence, particles, refined, ambiguity and whether its frame was scored). SIGTERM
stops it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from rbpose.client import TrackerClient
from rbpose.common.bus import StopFlag, session
from rbpose.common.config import bus_config_from, load_file


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", required=True)
    args = parser.parse_args()
    cfg = bus_config_from(load_file(args.config), env={}, base_dir=Path(args.config).parent, role="consumer")
    stop = StopFlag()
    with session(cfg) as s, TrackerClient(session=s) as client, client.poses() as poses:
        print(json.dumps({"ready": True}), flush=True)
        while not stop.is_set():
            est = poses.get(timeout=0.2)
            if est is not None:
                line = {"t": time.monotonic(), "wall_ns": time.time_ns(), "track": est.track, "status": est.status,
                        "frame_id": est.frame_id, "publish_ns": est.publish_ns,
                        "why": {"confidence": round(est.confidence, 3), "n": est.n_particles, "refined": est.refined,
                                "ambiguity": round(est.ambiguity, 3), "scored": "worker_encode" in est.latency_ms}}
                print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
