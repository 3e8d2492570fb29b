"""``rbpose up``: a deployment from one config file (router, GPU worker, filter, camera, a track) runs, serves
poses to a client of its router, and stops every process on SIGTERM."""

from __future__ import annotations

import os

import yaml
from busutil import client_config, first_pose, rbpose_up
from conftest import free_port

from rbpose.client import TrackerClient
from rbpose.common.bus import session
from rbpose.services.up import plan


def test_plan_lists_processes_in_order(tmp_path):
    cfg = {"router": {}, "gpu_worker": {"id": "g"}, "filter": {"workers": 2},
           "cameras": [{"id": "c", "source": "synthetic", "frames": 10}]}
    names = [n for n, _ in plan(cfg, "x.yaml")]
    assert names == ["router", "gpu", "filter0", "filter1", "camera-c"]


def test_up_serves_a_track_and_stops_cleanly(tmp_path, mustard_model):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = {
        "zenoh": {"mode": "client", "connect": [ep], "multicast": False},
        "router": {"listen": [ep]},
        "gpu_worker": {"id": "gpu0", "models": [str(mustard_model)], "threads": 1},
        "filter": {"workers": 1},
        "cameras": [{"id": "cam0", "source": "synthetic", "objects": "006_mustard_bottle", "frames": 30,
                     "fps": 15, "loop": True}],
        "tracks": [{"track": "t0", "object": "006_mustard_bottle", "camera": "cam0", "bbox": [250, 150, 120, 180]}],
    }
    path = tmp_path / "deploy.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, RBPOSE_MODELS=str(mustard_model.parent))
    with rbpose_up(path, env) as up, session(client_config(ep)) as s, TrackerClient(session=s) as client:
        client.wait_ready(120)
        assert up.wait_started(4)
        with client.poses(track="t0") as poses:
            got = first_pose(poses, up.proc, 90)
        assert got is not None and got.object == "006_mustard_bottle"


def test_a_camera_entry_with_depth_sends_it():
    """``depth: true`` passes ``--depth``; ``depth: stereo`` adds the stereo sensor's errors too; none, no depth."""
    cfg = {"cameras": [{"id": "a", "source": "realsense", "depth": True, "serial": "123"},
                       {"id": "b", "source": "synthetic", "depth": "stereo"}, {"id": "c", "source": "synthetic"}]}
    args = {n: a for n, a in plan(cfg, "x.yaml")}
    assert "--depth" in args["camera-a"] and "--depth-noise" not in args["camera-a"]
    assert args["camera-a"][args["camera-a"].index("--serial") + 1] == "123"
    b = args["camera-b"]
    assert "--depth" in b and b[b.index("--depth-noise") + 1] == "stereo"
    assert "--depth" not in args["camera-c"]
