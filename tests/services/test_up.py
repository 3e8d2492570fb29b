"""``rbpose up``: a deployment from one config file (router, GPU worker, filter, camera, a track) runs, serves
poses to a client of its router, and stops every process on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
import yaml
from busutil import client_config, wait_until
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
    proc = subprocess.Popen([sys.executable, "-m", "rbpose.services.cli", "up", "--config", str(path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[psutil.Process] = []
    try:
        with session(client_config(ep)) as s, TrackerClient(session=s) as client:
            client.wait_ready(120)
            assert wait_until(lambda: len(psutil.Process(proc.pid).children(recursive=True)) >= 4, 30)
            children = psutil.Process(proc.pid).children(recursive=True)
            with client.poses(track="t0") as poses:
                got = None
                end = time.monotonic() + 90
                while got is None and time.monotonic() < end:
                    got = poses.get(0.2)
            assert got is not None and got.object == "006_mustard_bottle"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
    _, alive = psutil.wait_procs(children, timeout=15)
    assert not alive, [c.cmdline() for c in alive]
